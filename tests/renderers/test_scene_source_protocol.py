"""Scene sources declare their capabilities (renderers.panorama.SceneSource); older sources keep working."""

from __future__ import annotations

import warnings

import pytest

from panoscan import registry
from panoscan.errors import PanoScanError
from renderers.panorama import SceneSource, check_scene_source, takes_visible_band
from renderers.procedural.source import ProceduralSource
from renderers.sources import FolderSource, open_source
from renderers.synthetic import SyntheticSource


def _source(declared=None, panorama=None):
    """A minimal source class; ``declared`` is its ``accepts_visible`` (left out when None)."""
    attrs = {"name": "t", "requires": (), "__len__": lambda self: 1,
             "panorama": panorama or (lambda self, index, seed: None)}
    if declared is not None:
        attrs["accepts_visible"] = declared
    return type("TinySource", (), attrs)()


def test_builtin_sources_declare_whether_they_take_the_visible_band():
    assert ProceduralSource.accepts_visible is True
    assert FolderSource.accepts_visible is False and SyntheticSource.accepts_visible is False
    assert isinstance(SyntheticSource(height=8), SceneSource)
    assert takes_visible_band(SyntheticSource(height=8)) is False
    assert takes_visible_band(ProceduralSource()) is True


def test_the_declaration_decides_not_the_signature():
    # declared False: no band, although panorama has the keyword; declared True behind **kwargs: the band
    assert takes_visible_band(_source(False, lambda self, index, seed, visible=None: None)) is False
    assert takes_visible_band(_source(True, lambda self, index, seed, **kw: None)) is True
    assert takes_visible_band(_source(True, lambda self, index, seed, *, visible=None: None)) is True


def test_older_sources_without_a_declaration_keep_working_with_a_warning():
    legacy = _source(None, lambda self, index, seed, visible=None: None)
    with pytest.warns(DeprecationWarning, match=r"TinySource: declare `accepts_visible = True`"):
        assert takes_visible_band(legacy) is True
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert takes_visible_band(legacy) is True  # warned once per class
        assert takes_visible_band(_source(None)) is False  # whole panoramas, nothing to say
        assert takes_visible_band(_source(None, lambda self, *a, **kw: None)) is False  # as before: by name


def test_wrong_declarations_and_non_sources_are_refused_clearly():
    with pytest.raises(PanoScanError, match=r"TinySource: accepts_visible must be True or False, got 'yes'"):
        takes_visible_band(_source("yes"))
    with pytest.raises(PanoScanError, match=r"declares accepts_visible = True, but its panorama\(\) takes no "
                                            r"`visible` keyword"):
        check_scene_source(_source(True))
    with pytest.raises(PanoScanError, match=r"object: has no panorama\(index, seed\) method"):
        check_scene_source(object())


def test_open_source_checks_what_the_registry_made():
    registry.register("scenes", "zz-not-a-source", "collections:OrderedDict")
    try:
        with pytest.raises(PanoScanError, match=r"--source 'zz-not-a-source': OrderedDict: has no panorama"):
            open_source("zz-not-a-source")
    finally:
        registry.unregister("scenes", "zz-not-a-source")
    assert isinstance(open_source("synthetic", height=8), SyntheticSource)
