"""The scene file, schema version 1 (docs/FORMAT.md): a streaming writer, a lazy reader and a validator.

One HDF5 file per scene::

    /events/x (u2), /events/y (u2), /events/t (i8, us), /events/p (i1, +-1)   1-D, chunked, compressed
    /events/ms_to_idx (i8)       ms_to_idx[k] = index of the first event with t >= k * 1000 us,
                                 k = 0 .. ceil(t_last / 1000) (the DSEC convention; t >= 0)
    /trajectory/t (i8 us), /trajectory/q (N x 4 f8, w x y z, camera-to-world)
    /calibration (attrs)         width, height, K (3 x 3), distortion, dist_coeffs
    /gt/luma (H x 2H f4 in [0, 1]), /gt/mask (H x 2H u1 in {0, 1}), /gt/linear (optional); attr y_white
    /frames (T x h x w f4), /frames_t (T i8)  optional
    root attrs                   schema_version, scene_id, split, seed, source, sensor, scan, simulator,
                                 renderer, panoscan_version, git_hash, created (+ versions, machine, ...)
                                 content: "scene" (default), "events" (simulate) or "capture" (a real
                                 recording: no /gt, optional trajectory; CAPTURE_REQUIRED_ATTRS)

Dict, list and tuple attribute values are stored as JSON strings (their keys listed in the root attribute
``_json_attrs``) and decoded by the reader. The event filters, the writer's memory bound and the
``.partial`` rename are described in docs/FORMAT.md.

Modules: :mod:`~panoscan.format.writer` (:class:`SceneWriter`), :mod:`~panoscan.format.reader`
(:class:`Scene`), :mod:`~panoscan.format.validator` (:func:`validate`, :class:`Problem`) and
:mod:`~panoscan.format._common` (schema constants, attribute encoding, ``ms_to_idx``, checksums).
"""

from panoscan.format._common import (
    CAPTURE_REQUIRED_ATTRS,
    COMPRESSION_PRESETS,
    CONTENTS,
    EVENT_FIELDS,
    REQUIRED_ATTRS,
    SCHEMA_VERSION,
    build_ms_to_idx,
    file_sha256,
)
from panoscan.format.reader import Scene, content_digest
from panoscan.format.validator import Problem, validate
from panoscan.format.writer import SceneWriter

__all__ = ["SCHEMA_VERSION", "REQUIRED_ATTRS", "CAPTURE_REQUIRED_ATTRS", "CONTENTS", "COMPRESSION_PRESETS",
           "EVENT_FIELDS", "SceneWriter", "Scene", "Problem", "validate", "file_sha256", "build_ms_to_idx",
           "content_digest"]
