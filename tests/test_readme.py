"""The README and the documentation site stay true: their commands, their Python blocks, the
site's strict build and the README's size."""

import os
import re
import subprocess
import sys
import warnings
from pathlib import Path

import pytest

ROOT = Path(__file__).parents[1]
README = ROOT / "README.md"
DOC_PAGES = sorted(p for p in (ROOT / "docs").rglob("*.md") if "api" not in p.parts)
README_LIMIT = 16 * 1024  # bytes: a landing page, the details live under docs/


def code_blocks(path: Path, language: str) -> list[str]:
    return re.findall(rf"^```{language}\n(.*?)^```", path.read_text(), flags=re.S | re.M)


def test_ci_runs_the_readme_install_and_test_commands():
    install, test = (block.strip() for block in code_blocks(README, "bash")[:2])
    ci = (ROOT / ".ci" / "run").read_text().splitlines()
    assert install in ci and test in ci


def test_readme_is_a_landing_page():
    text = README.read_text()
    assert len(text.encode()) <= README_LIMIT
    # the quick start comes right after install and test, before any detail
    assert text.index("## Quick start") < text.index("## Use VGGT-1B's weights")
    assert text.index("## Test") < text.index("## Quick start")


@pytest.mark.parametrize("page", [README, *DOC_PAGES], ids=lambda p: p.relative_to(ROOT).as_posix())
def test_python_blocks_run(page):
    """Each page's Python blocks run in order in one namespace (a later block may use an
    earlier one's names), as a reader would paste them."""
    namespace: dict = {}
    for block in code_blocks(page, "python"):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            exec(compile(block, str(page), "exec"), namespace)


def test_the_python_examples_are_where_readers_look():
    counts = {p.name: len(code_blocks(p, "python")) for p in [README, *DOC_PAGES]}
    assert counts["README.md"] >= 1
    assert counts["pe.md"] >= 1 and counts["model.md"] >= 1 and counts["data.md"] >= 1


def test_every_docs_page_is_in_the_site_nav():
    nav = (ROOT / "mkdocs.yml").read_text()
    for page in DOC_PAGES:
        assert page.relative_to(ROOT / "docs").as_posix() in nav, page


def test_readme_links_point_at_files_that_exist():
    for target in re.findall(r"\]\(([^)#]+)(?:#[^)]*)?\)", README.read_text()):
        if not target.startswith(("http://", "https://")):
            assert (ROOT / target).exists(), target


@pytest.mark.slow
def test_mkdocs_builds_strict_with_api_pages(tmp_path):
    site = tmp_path / "site"
    out = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "-d", str(site)],
        cwd=ROOT, capture_output=True, text=True, timeout=300,
        env={**os.environ, "NO_MKDOCS_2_WARNING": "1"},
    )  # fmt: skip
    assert out.returncode == 0, out.stderr[-3000:]
    assert "WARNING" not in out.stderr
    api = (site / "api" / "pe" / "index.html").read_text()
    # mkdocstrings rendered the docstrings, not just the headings
    assert "multiview_attention" in api and "world-to-camera" in api
    assert (site / "study-small-cpu" / "index.html").is_file()


@pytest.mark.slow
def test_mkdocs_strict_fails_on_a_dead_link_or_anchor(tmp_path):
    """The site's link checks are real: with mkdocs.yml's validation settings, a dead link and
    a dead anchor each fail the strict build."""
    import yaml

    validation = yaml.safe_load((ROOT / "mkdocs.yml").read_text())["validation"]
    (tmp_path / "mkdocs.yml").write_text(
        yaml.safe_dump({"site_name": "t", "validation": validation})
    )
    docs = tmp_path / "docs"
    docs.mkdir()
    (docs / "other.md").write_text("# Other\n")
    for link in ("nowhere.md", "other.md#no-such-heading"):
        (docs / "index.md").write_text(f"# x\n\n[dead]({link})\n")
        out = subprocess.run(
            [sys.executable, "-m", "mkdocs", "build", "--strict", "-d", str(tmp_path / "site")],
            cwd=tmp_path, capture_output=True, text=True, timeout=120,
            env={**os.environ, "NO_MKDOCS_2_WARNING": "1"},
        )  # fmt: skip
        assert out.returncode != 0 and link.split("#")[-1] in out.stderr, out.stderr[-2000:]


def quickstart_commands() -> list[str]:
    (block,) = [b for b in code_blocks(README, "bash") if "experiment=quickstart" in b]
    return block.strip().splitlines()


@pytest.mark.slow
def test_the_quick_start_as_written_ends_in_a_viewable_cloud_and_its_depth_error(tmp_path):
    """The README's quick start, pasted into a fresh folder: its four commands as written, the
    training shortened by overrides (the full run is what BENCHMARKS.md times)."""
    import json
    import shlex

    from mvdepth.export.viewer import prediction_scene

    commands = quickstart_commands()
    assert len(commands) <= 4 and [c.split()[0] for c in commands] == [
        ".venv/bin/mvdepth-train", ".venv/bin/python", ".venv/bin/mvdepth-predict",
        ".venv/bin/mvdepth-view",
    ]  # fmt: skip
    shorter = [
        "train.steps=2", "data.image_width=56", "data.max_images=4", "data.views=[2,2]",
        "data.val.0.items=1", "data.val.0.image_size=[28,56]",
    ]  # fmt: skip
    bin_dir = Path(sys.executable).parent
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    printed = []
    for command, extra in zip(commands[:3], (shorter, [], []), strict=True):
        argv = shlex.split(command)
        argv[0] = str(bin_dir / Path(argv[0]).name)
        argv = [str(ROOT / a) if a.startswith("tools/") else a for a in argv] + extra
        out = subprocess.run(
            argv, cwd=tmp_path, capture_output=True, text=True, env=env, timeout=600
        )
        assert out.returncode == 0, (command, out.stderr[-3000:])
        printed.append(out.stdout)
    assert "mvdepth-predict runs/quickstart/dppe_dual-seed0" in printed[0]  # its next steps
    assert "depth error vs ground truth" in printed[2] and "median-aligned" in printed[2]
    record = json.loads((tmp_path / "pred" / "prediction.json").read_text())
    assert record["step"] == 2 and record["depth_error"]["overall"]["abs_rel_aligned"] > 0
    # what the fourth command serves: the prediction folder as a scene, one cloud per view
    scene = prediction_scene(tmp_path / commands[3].split()[-1])
    assert len(scene.names) == 4 and all((depth > 0).any() for depth in scene.depths)
