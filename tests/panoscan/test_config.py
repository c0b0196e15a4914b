import dataclasses

import pytest

from panoscan.config import apply_overrides, from_dict, parse_overrides, to_dict
from panoscan.errors import PanoScanError, UnknownNameError


@dataclasses.dataclass(frozen=True)
class Cfg:
    a: int = 1
    b: float = 0.5
    c: str = "x"
    d: bool = False
    e: tuple[float, float] = (1.0, 2.0)
    f: int | None = None


def test_round_trip():
    cfg = Cfg(a=3, e=(0.1, 0.2), f=7)
    assert from_dict(Cfg, to_dict(cfg)) == cfg


def test_overrides_convert_types_and_keep_original():
    cfg = Cfg()
    new = apply_overrides(cfg, ["a=4", "b=1e-3", "d=true", "e=3,4", "f=none"])
    assert new == Cfg(a=4, b=1e-3, d=True, e=(3.0, 4.0), f=None)
    assert cfg == Cfg()


def test_bad_override_names_field():
    with pytest.raises(UnknownNameError, match="did you mean 'b'"):
        apply_overrides(Cfg(), {"bb": 1})
    with pytest.raises(PanoScanError, match=r"Cfg\.a"):
        apply_overrides(Cfg(), {"a": "many"})
    with pytest.raises(PanoScanError, match="key=value"):
        parse_overrides(["novalue"])
