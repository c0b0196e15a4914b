import pytest

from panoscan import registry
from panoscan.errors import DuplicateNameError, PanoScanError, UnknownNameError


@pytest.fixture
def cleanup():
    added = []
    yield added
    for group, name in added:
        registry.unregister(group, name)


def test_groups_are_the_design_groups():
    assert registry.GROUPS == ("methods", "renderers", "scenes", "metrics")


def test_register_is_lazy_and_resolves(cleanup):
    registry.register("methods", "zz-lazy", "json:dumps")
    cleanup.append(("methods", "zz-lazy"))
    assert "zz-lazy" in registry.names("methods")
    import json

    assert registry.get("methods", "zz-lazy") is json.dumps


def test_unknown_name_lists_known_and_suggests(cleanup):
    registry.register("methods", "accumulate-test", "json:dumps")
    cleanup.append(("methods", "accumulate-test"))
    with pytest.raises(UnknownNameError) as err:
        registry.get("methods", "acumulate-test")
    msg = str(err.value)
    assert "did you mean 'accumulate-test'" in msg
    assert "known:" in msg and "accumulate-test" in msg


def test_unknown_group():
    with pytest.raises(UnknownNameError, match="registry group"):
        registry.names("widgets")


def test_duplicate_name_is_an_error(cleanup):
    registry.register("metrics", "zz-dup", "json:dumps")
    cleanup.append(("metrics", "zz-dup"))
    with pytest.raises(DuplicateNameError):
        registry.register("metrics", "zz-dup", "json:loads")
    registry.register("metrics", "zz-dup", "json:loads", replace=True)
    import json

    assert registry.get("metrics", "zz-dup") is json.loads


def test_entry_point_clash_with_builtin(monkeypatch):
    builtin = dict(registry.BUILTINS["renderers"])
    monkeypatch.setitem(registry.BUILTINS, "renderers", {**builtin, "zz-ep": "json:dumps"})
    registry._cache.pop("renderers", None)

    class EP:
        name, value = "zz-ep", "json:loads"

    monkeypatch.setattr(registry.metadata, "entry_points", lambda group: [EP()] if group == "panoscan.renderers" else [])
    try:
        assert registry.entries("renderers")["zz-ep"] == "json:dumps"  # the built-in stays, the others too
        assert "remap" in registry.names("renderers")
        assert "clashes" in registry.problems("renderers")["zz-ep"]
    finally:
        registry._cache.pop("renderers", None)


def test_clashing_entry_point_does_not_break_ls_or_bench(monkeypatch, capsys):
    """A third-party method named like a built-in is listed with its error; every other method still runs."""
    import json

    from panoscan.cli import main

    class EP:
        name, value = "gray", "someone_else.plugin:Gray"

    class Twin:
        name, value = "zz-twin", "a:B"

    class Twin2:
        name, value = "zz-twin", "c:D"

    monkeypatch.setattr(registry.metadata, "entry_points",
                        lambda group: [EP(), Twin(), Twin2()] if group == "panoscan.methods" else [])
    registry._cache.pop("methods", None)
    try:
        assert main(["ls", "methods", "--json"]) == 0
        rows = {(r["name"], r["target"]): r for r in json.loads(capsys.readouterr().out)}
        assert "error" not in rows[("gray", "baselines.gray:Gray")]
        assert "clashes with the built-in" in rows[("gray", None)]["error"]
        assert "registered twice" in rows[("zz-twin", None)]["error"]
        assert "accumulate" in registry.names("methods")
        with pytest.raises(DuplicateNameError, match="registered twice"):
            registry.get("methods", "zz-twin")
    finally:
        registry._cache.pop("methods", None)


def test_entry_point_is_found(monkeypatch):
    class EP:
        name, value = "zz-plugin", "json:dumps"

    monkeypatch.setattr(registry.metadata, "entry_points", lambda group: [EP()] if group == "panoscan.scenes" else [])
    registry._cache.pop("scenes", None)
    try:
        assert registry.target("scenes", "zz-plugin") == "json:dumps"
    finally:
        registry._cache.pop("scenes", None)


def test_broken_target_names_the_plugin(cleanup):
    registry.register("methods", "zz-broken", "no_such_module_xyz:Thing")
    cleanup.append(("methods", "zz-broken"))
    with pytest.raises(PanoScanError, match="zz-broken"):
        registry.get("methods", "zz-broken")
    registry.register("methods", "zz-noattr", "json:nope", replace=True)
    cleanup.append(("methods", "zz-noattr"))
    with pytest.raises(PanoScanError, match="no attribute 'nope'"):
        registry.get("methods", "zz-noattr")


def test_bad_target_format():
    with pytest.raises(PanoScanError, match="module:attr"):
        registry.register("methods", "zz-bad", "json.dumps")
