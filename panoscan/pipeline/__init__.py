"""The pipeline: it drives the renderers and the simulator to make and import datasets.

:mod:`~panoscan.pipeline.generate` (scene -> scan -> frames -> events -> scene file, for a whole dataset;
its config :mod:`~panoscan.pipeline.generate_config`, one scene :mod:`~panoscan.pipeline.generate_scene`,
the disk and time estimates :mod:`~panoscan.pipeline.generate_estimate`),
:mod:`~panoscan.pipeline.capture` with :mod:`~panoscan.pipeline.readers` (real recordings -> capture
scenes), :mod:`~panoscan.pipeline.simulate` (a video or frame stack -> events),
:mod:`~panoscan.pipeline.execution` (local pool / Dask), :mod:`~panoscan.pipeline.dataset_card`
(DATASET.md), :mod:`~panoscan.pipeline.inspect_scene` and :mod:`~panoscan.pipeline.contact_sheet`
(pictures of scenes and panoramas). It sits above the core, the simulator and the renderers, and below the
benchmark and the CLI.
"""
