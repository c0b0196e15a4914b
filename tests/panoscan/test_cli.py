import json
import subprocess
import sys

import pytest

from panoscan.cli import main


def test_version(capsys):
    with pytest.raises(SystemExit) as ex:
        main(["--version"])
    assert ex.value.code == 0
    assert "panoscan" in capsys.readouterr().out


def test_no_command_prints_help(capsys):
    assert main([]) == 2
    assert "usage: panoscan" in capsys.readouterr().out


@pytest.mark.parametrize("group", ["methods", "renderers", "scenes", "metrics"])
def test_ls_json_is_a_list(group, capsys):
    assert main(["ls", group, "--json"]) == 0

    def no_constants(name):
        raise ValueError(f"not JSON: {name}")

    data = json.loads(capsys.readouterr().out, parse_constant=no_constants)
    assert isinstance(data, list)
    for item in data:
        assert {"name", "target"} <= set(item)
        assert "error" not in item, item


def test_unknown_group_is_usage_error(capsys):
    with pytest.raises(SystemExit) as ex:
        main(["ls", "widgets"])
    assert ex.value.code == 2


HEAVY = ("torch", "mitsuba", "cv2", "drjit", "numba")


def test_help_and_import_leave_heavy_modules_unimported():
    code = (
        "import sys, contextlib, io\n"
        "import panoscan\n"
        "from panoscan.cli import main\n"
        "with contextlib.redirect_stdout(io.StringIO()):\n"
        "    try:\n        main(['--help'])\n"
        "    except SystemExit:\n        pass\n"
        f"print([m for m in {HEAVY!r} if m in sys.modules])\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]", out


def test_each_subcommand_help_is_light():
    from panoscan.cli import COMMANDS

    for name in COMMANDS:
        code = (
            "import sys, contextlib, io\nfrom panoscan.cli import main\n"
            "with contextlib.redirect_stdout(io.StringIO()):\n"
            f"    try:\n        main([{name!r}, '--help'])\n"
            "    except SystemExit:\n        pass\n"
            f"print([m for m in ('torch', 'mitsuba', 'cv2') if m in sys.modules])\n"
        )
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
        assert out.strip() == "[]", (name, out)


def test_ls_metrics_shows_direction_and_range(capsys):
    assert main(["ls", "metrics"]) == 0
    out = capsys.readouterr().out
    assert "better" in out.splitlines()[0] and "range" in out.splitlines()[0]
    psnr = next(line for line in out.splitlines() if line.startswith("psnr"))
    assert "higher" in psnr and "[0, inf]" in psnr
