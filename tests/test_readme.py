"""The README and docs/ as tests: what a reader copies must work.

- Every fenced `bash` or `python` block of README.md and docs/**/*.md runs from the repository root with
  the venv's bin on PATH and must exit 0. Blocks fenced `sh`, `text`, `yaml` or `py` are shown, not run
  (a training run, a code fragment to paste into a module). README blocks are the quick lane's; the
  longer examples of docs/ are slow.
- The README's two set-up commands are too long to run here; they must be the one `.ci/run` runs (its
  install step, then the tests) and the same install step followed by the demo.
- The README's command table names every subcommand of both command lines, and nothing else.
- Every scenario shown in a `yaml` block of docs/ loads through the scenario schema.
- Every relative link and picture points at a file of the repository, and every repository path named in
  inline code (`flightstack/peer.py`, `calibration/bench/`) exists, so a moved file shows in the docs.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest
import yaml

from flightstack import cli as flightstack_cli
from flightstack.scenario import parse_scenario
from sim_bullet import cli as sim_cli
from tests.support import REPO

README = REPO / "README.md"
PAGES = (README, *sorted((REPO / "docs").rglob("*.md")))
RUN_LANGUAGES = ("bash", "python")
SNIPPET_TIMEOUT_S = 300
DEMO_STEP = ".venv/bin/flightstack demo"
TEST_STEP = ".venv/bin/python -m pytest -q -n 2 --dist loadgroup"

_FENCE = re.compile(r"^```([\w-]*)[ \t]*\n(.*?)^```[ \t]*$", re.MULTILINE | re.DOTALL)
_LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)\)")
_SUBCOMMANDS = re.compile(r"\{([a-z0-9_,-]+)\}")
_REPO_PATH = re.compile(r"`((?:flightstack|sim_bullet|calibration|policies|tools|tests|docs|\.ci)/[^`\s]*)`")
_PLACEHOLDER = re.compile(r"[<>*A-Z]")  # calibration/profiles/<airframe>.yaml, policies/NAME


@dataclass(frozen=True)
class Block:
    page: Path
    line: int
    language: str
    text: str

    @property
    def where(self) -> str:
        return f"{self.page.relative_to(REPO)}:{self.line}"


def blocks(page: Path) -> list[Block]:
    text = page.read_text()
    return [Block(page, text.count("\n", 0, m.start()) + 1, m.group(1), m.group(2)) for m in _FENCE.finditer(text)]


def ci_set_up_steps() -> list[str]:
    """The steps of the line in .ci/run that creates the venv: install, then run the tests."""
    lines = [line.strip() for line in (REPO / ".ci" / "run").read_text().splitlines()]
    set_up = [line for line in lines if line.startswith("python3 -m venv")]
    assert len(set_up) == 1, f".ci/run: expected one set-up line starting 'python3 -m venv', got {set_up}"
    return set_up[0].split(" && ")


def is_set_up_command(block: Block) -> bool:
    return block.page == README and block.text.strip().startswith("python3 -m venv")


def runnable() -> list[Block]:
    return [b for page in PAGES for b in blocks(page) if b.language in RUN_LANGUAGES and not is_set_up_command(b)]


def _case(block: Block):
    marks = () if block.page == README else (pytest.mark.slow,)
    return pytest.param(block, id=block.where, marks=marks)


@pytest.mark.parametrize("block", [_case(b) for b in runnable()])
def test_snippet_runs(block: Block) -> None:
    bin_dir = Path(sys.executable).parent
    env = {**os.environ, "PATH": f"{bin_dir}{os.pathsep}{os.environ.get('PATH', '')}", "MPLBACKEND": "Agg"}
    shell = ["bash", "-euo", "pipefail", "-c"] if block.language == "bash" else [sys.executable, "-c"]
    command = [*shell, block.text]
    done = subprocess.run(command, cwd=REPO, env=env, capture_output=True, text=True, timeout=SNIPPET_TIMEOUT_S)
    assert done.returncode == 0, (
        f"{block.where}: the {block.language} snippet exited {done.returncode}\n"
        f"--- snippet\n{block.text}--- stdout (end)\n{done.stdout[-3000:]}\n--- stderr (end)\n{done.stderr[-3000:]}"
    )


def test_readme_has_runnable_snippets() -> None:
    assert any(b.page == README for b in runnable()), "README.md: no runnable bash or python block"


def test_the_two_set_up_commands_are_what_ci_runs() -> None:
    ci = ci_set_up_steps()
    assert ci[-1] == TEST_STEP, f".ci/run: the set-up line must end by running the tests ({TEST_STEP!r}), got {ci}"
    commands = [b for b in blocks(README) if is_set_up_command(b)]
    assert [b.language for b in commands] == ["bash", "bash"], [b.where for b in commands]
    demo, tests = (b.text.strip().split(" && ") for b in commands)
    assert tests == ci, f"README.md:{commands[1].line}: the test command differs from .ci/run's"
    assert demo == [*ci[:-1], DEMO_STEP], f"README.md:{commands[0].line}: set up as .ci/run does, then {DEMO_STEP}"


@pytest.mark.parametrize(("program", "parser"), [("flightstack", flightstack_cli), ("sim-bullet", sim_cli)])
def test_the_command_table_names_every_subcommand(program: str, parser) -> None:
    found = _SUBCOMMANDS.search(parser.build_parser().format_usage())
    assert found, f"{program}: no subcommands in its usage line"
    subcommands = set(found.group(1).split(","))
    rows = re.findall(rf"^\| `{re.escape(program)} ([a-z0-9_-]+)", README.read_text(), re.MULTILINE)
    assert subcommands - set(rows) == set(), f"README.md: the command table lacks these {program} commands"
    assert set(rows) - subcommands == set(), f"README.md: the command table names {program} commands that do not exist"


def shown_scenarios() -> list[Block]:
    shown = []
    for page in PAGES:
        for block in blocks(page):
            data = yaml.safe_load(block.text) if block.language == "yaml" else None
            if isinstance(data, dict) and {"name", "arena", "swarm"} <= data.keys():
                shown.append(block)
    return shown


@pytest.mark.parametrize("block", [pytest.param(b, id=b.where) for b in shown_scenarios()])
def test_every_scenario_shown_loads(block: Block) -> None:
    scenario = parse_scenario(yaml.safe_load(block.text), block.where)
    assert scenario.name


def test_the_docs_show_scenarios() -> None:
    assert shown_scenarios(), "docs/: no scenario shown in a yaml block"


@pytest.mark.parametrize("page", [pytest.param(p, id=str(p.relative_to(REPO))) for p in PAGES])
def test_every_relative_link_resolves(page: Path) -> None:
    prose = _FENCE.sub("", page.read_text())
    missing = []
    for target in _LINK.findall(prose):
        path = target.split("#", 1)[0]
        if not path or re.match(r"[a-z][a-z0-9+.-]*:", path):  # an anchor on the page, or a URL
            continue
        if not (page.parent / path).exists():
            missing.append(target)
    assert missing == [], f"{page.relative_to(REPO)}: links to files that do not exist"


@pytest.mark.parametrize("page", [pytest.param(p, id=str(p.relative_to(REPO))) for p in PAGES])
def test_every_repository_path_named_exists(page: Path) -> None:
    prose = _FENCE.sub("", page.read_text())
    named = [path for path in _REPO_PATH.findall(prose) if not _PLACEHOLDER.search(path)]
    missing = [path for path in named if not (REPO / path).exists()]
    assert missing == [], f"{page.relative_to(REPO)}: names repository paths that do not exist"
