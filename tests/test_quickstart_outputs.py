"""The README Quickstart's outputs in the repository root are ignored by git (a clone stays clean)."""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _quickstart_outputs() -> list[str]:
    """Every relative path the README's Quickstart block writes (``--out X`` and positional PNG/HTML outputs)."""
    text = (ROOT / "README.md").read_text()
    block = text[text.index("## Quickstart"):]
    block = block[:block.index("```", block.index("```") + 3)]
    outs = set(re.findall(r"--out\s+(\S+)", block))
    inspect_pngs = {Path(p).stem + ".png" for p in re.findall(r"panoscan inspect\s+(\S+\.h5)(?!\S*\s+--out)", block)}
    return sorted(o for o in outs | inspect_pngs if not o.startswith(("/", "~", "$")))


@pytest.mark.skipif(shutil.which("git") is None or not (ROOT / ".git").exists(), reason="not a git checkout")
def test_quickstart_outputs_are_ignored():
    outs = _quickstart_outputs()
    assert {"leaderboard.html", "results", "scene_000000.png"} <= set(outs) or "data/quick" in outs, outs
    for rel in [o if Path(o).suffix else f"{o}/manifest.json" for o in outs] + ["scene_000000.png"]:
        rc = subprocess.run(["git", "check-ignore", "-q", "--no-index", rel], cwd=ROOT).returncode
        assert rc == 0, f"{rel} (written by the README Quickstart) is not ignored by .gitignore"


def test_readme_says_which_methods_exist_and_keeps_measurements_in_performance_md():
    from panoscan import registry

    readme = (ROOT / "README.md").read_text()
    top = readme[:readme.index("## Quickstart")]
    for name in registry.names("methods"):
        assert f"`{name}`" in top, f"method {name!r} is not named at the top of the README"
    assert "not a reconstruction" in top and "--skip-bad" in readme
    assert "previous release" not in readme and "slower than in the morning" not in readme
    perf = (ROOT / "docs" / "PERFORMANCE.md").read_text()
    scripts = set(re.findall(r"tests/perf/[\w]+\.py", perf))
    assert scripts and all((ROOT / s).is_file() for s in scripts), scripts
