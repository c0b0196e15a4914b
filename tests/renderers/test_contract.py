from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from panoscan import registry
from panoscan.geometry import Camera


@pytest.mark.parametrize("name", ["remap", "mitsuba"])
def test_renderer_plugin_contract(name):
    cls = registry.get("renderers", name)
    assert cls.name == name
    assert isinstance(cls.requires, tuple)
    assert dataclasses.is_dataclass(cls.Config) and cls.Config.__dataclass_params__.frozen
    default = cls()
    assert default.config == cls.Config()
    assert cls(cls.Config()).config == default.config
    if "mitsuba" in cls.requires:
        pytest.importorskip("mitsuba")
    frames = default.render(np.full((16, 32), 0.5, np.float32), Camera.pinhole(8, 6, 60.0), np.eye(3)[None])
    assert frames.shape == (1, 6, 8) and frames.dtype == np.float32
    np.testing.assert_allclose(frames, 0.5, atol=1e-5)


def test_folder_source_contract(tmp_path):
    import cv2

    cv2.imwrite(str(tmp_path / "a.png"), np.zeros((8, 16, 3), np.uint8))
    cls = registry.get("scenes", "folder")
    assert cls.name == "folder" and isinstance(cls.requires, tuple)
    assert dataclasses.is_dataclass(cls.Config) and cls.Config.__dataclass_params__.frozen
    src = cls(config=cls.Config(path=str(tmp_path)))
    assert len(src) == 1 and src.panorama(0, 0).shape == (8, 16)
    assert len(cls(path=str(tmp_path))) == 1
