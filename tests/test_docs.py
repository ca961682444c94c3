"""The README and docs/ stay true: every link names a file and heading that exist, the README's first
commands name things that exist, and every job of its "What is here" table starts with ``--help``
and knows the flags the table shows.

Checked against the real file system and the jobs' real command lines (each job run with --help,
all in one subprocess so that torch is imported once).  Headings are matched by GitHub's anchor
rule: lower case, punctuation and symbols dropped, each space a hyphen, a repeated heading -1, -2.
"""
from __future__ import annotations

import functools
import json
import re
import subprocess
import sys
import tomllib
import unicodedata
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PAGES = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md")), REPO / "tests" / "README.md"]
LINK = re.compile(r"(?<!!)\[[^\]]*\]\(([^)\s]+)\)")


def _prose(text: str) -> list[str]:
    """The lines outside fenced code blocks."""
    out, fence = [], False
    for line in text.splitlines():
        if line.lstrip().startswith("```"):
            fence = not fence
            continue
        if not fence:
            out.append(line)
    return out


def github_slug(heading: str) -> str:
    """GitHub's anchor of a heading (github-slugger): lower case; letters, numbers, marks, '_', '-'
    and spaces kept, everything else dropped; spaces become hyphens."""
    text = heading.strip().lower()
    kept = "".join(c for c in text if c in " -_" or unicodedata.category(c)[0] in "LNM")
    return kept.replace(" ", "-")


def anchors(page: Path) -> set[str]:
    seen: dict[str, int] = {}
    out = set()
    for line in _prose(page.read_text()):
        m = re.match(r"^#{1,6} (.+?)\s*#*\s*$", line)
        if not m:
            continue
        slug = github_slug(m.group(1))
        n = seen.get(slug, 0)
        seen[slug] = n + 1
        out.add(slug if n == 0 else f"{slug}-{n}")
    return out


def broken_links(pages: list[Path]) -> list[str]:
    problems = []
    for page in pages:
        for line in _prose(page.read_text()):
            for target in LINK.findall(line):
                if re.match(r"^[a-z]+:", target):  # http:, https:, mailto:
                    continue
                path, _, anchor = target.partition("#")
                dest = (page.parent / path).resolve() if path else page
                if not dest.exists():
                    problems.append(f"{page.relative_to(REPO)}: link {target!r}: no file {path!r}")
                elif anchor and (dest.suffix != ".md" or anchor not in anchors(dest)):
                    problems.append(f"{page.relative_to(REPO)}: link {target!r}: no heading #{anchor} in "
                                    f"{dest.relative_to(REPO)}")
    return problems


def test_github_slug_rule_on_known_headings():
    # anchors as GitHub renders them (checked by hand on github.com pages of the same form)
    assert github_slug("Decisions: where the paper is silent, ambiguous, or where we depart from it") == \
        "decisions-where-the-paper-is-silent-ambiguous-or-where-we-depart-from-it"
    assert github_slug("The batch (loader → model, losses, trainer)") == "the-batch-loader--model-losses-trainer"
    assert github_slug("Real-data samples: `../shared`") == "real-data-samples-shared"
    assert github_slug("Model `semismd.model.SemiSMD`") == "model-semismdmodelsemismd"


def test_every_link_in_the_readme_and_docs_names_a_file_and_heading_that_exist(tmp_path):
    assert broken_links(PAGES) == []
    # the checker itself: a page with a broken file link and a broken heading link is caught
    (tmp_path / "a.md").write_text("# Title\n\n## Real part\n\n[ok](#real-part) [f](missing.md) "
                                   "[h](a.md#no-such-heading)\n```\n[in code](nowhere.md)\n```\n")
    assert [p.split(": ", 1)[1] for p in broken_links_in(tmp_path / "a.md")] == [
        "link 'missing.md': no file 'missing.md'", "link 'a.md#no-such-heading': no heading #no-such-heading in a.md"]


def broken_links_in(page: Path) -> list[str]:
    global REPO
    saved, REPO = REPO, page.parent
    try:
        return broken_links([page])
    finally:
        REPO = saved


def _readme_blocks() -> list[str]:
    return re.findall(r"```bash\n(.*?)```", (REPO / "README.md").read_text(), re.S)


def test_the_readmes_first_two_commands_name_what_exists():
    """The install + demo command and the test command: the extra, the Python the venv is made with,
    the demo's script and flag, pytest in the dev extra."""
    first, second = _readme_blocks()[:2]
    assert first.strip() == ("python3.11 -m venv .venv && .venv/bin/pip install -e '.[dev]' && "
                             ".venv/bin/python jobs/train_synthetic.py --demo")
    assert second.strip() == ".venv/bin/python -m pytest"
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    assert "dev" in project["optional-dependencies"]
    assert any(d.startswith("pytest") for d in project["optional-dependencies"]["dev"])
    spec = project["requires-python"]
    assert re.fullmatch(r">=\s*3\.(\d+).*", spec) and int(re.match(r">=\s*3\.(\d+)", spec).group(1)) <= 11, spec
    assert (REPO / "jobs" / "train_synthetic.py").is_file()
    assert "--demo" in _help_of_every_job()["train_synthetic"][1]


_HELP_RUNNER = r"""
import contextlib, io, json, runpy, sys
out = {}
for name in sys.argv[1:]:
    buf = io.StringIO()
    sys.argv = [f"jobs/{name}.py", "--help"]
    code = 0
    with contextlib.redirect_stdout(buf), contextlib.redirect_stderr(buf):
        try:
            runpy.run_path(f"jobs/{name}.py", run_name="__main__")
        except SystemExit as e:
            code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
    out[name] = [code, buf.getvalue()]
print(json.dumps(out))
"""


@functools.lru_cache(maxsize=None)
def _help_of_every_job() -> dict[str, tuple[int, str]]:
    """``jobs/<name>.py --help`` of every job script: (exit code, output), all in one process."""
    names = sorted(p.stem for p in (REPO / "jobs").glob("*.py"))
    proc = subprocess.run([sys.executable, "-c", _HELP_RUNNER, *names], cwd=REPO, capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return {k: tuple(v) for k, v in json.loads(proc.stdout.splitlines()[-1]).items()}


def table_commands() -> list[str]:
    """The commands of the README's "What is here" table (second column, inside backticks)."""
    text = (REPO / "README.md").read_text()
    section = text.split("## What is here", 1)[1].split("\n## ", 1)[0]
    rows = [line for line in section.splitlines() if line.startswith("| ") and not line.startswith("| step")]
    commands = []
    for row in rows:
        cell = row.split(" | ")[1]
        commands += re.findall(r"`([^`]+)`", cell)
    return commands


def test_every_job_of_the_readme_table_starts_with_help_and_knows_the_flags_shown():
    jobs: dict[str, set[str]] = {}
    scripts = []
    for command in table_commands():
        m = re.match(r"(?:python |accelerate launch \.\.\. )?jobs/(\S+)", command)
        if not m:
            continue  # "(or s3://...)"-style fragments and "accelerate launch ..."
        target = m.group(1)
        if target.endswith(".sh"):
            scripts.append(target)
            continue
        names = re.sub(r"\{([^}]*)\}", lambda g: "|".join(g.group(1).split(",")), target)
        stems = ([names.replace(".py", "")] if "|" not in names else
                 [names.split("_")[0] + "_" + v for v in re.search(r"_([a-z|]+)\.py", names).group(1).split("|")])
        flags = set(re.findall(r"(?<![\w-])(--[a-z][a-z0-9-]*)", command))
        for stem in stems:
            assert (REPO / "jobs" / f"{stem}.py").is_file(), command
            jobs.setdefault(stem, set()).update(flags)
    assert {"build_shards", "train_synthetic", "train_nuscenes", "train_ddad", "evaluate", "compare_runs", "infer",
            "export_model", "benchmark_data", "benchmark_model"} <= set(jobs), sorted(jobs)
    helps = _help_of_every_job()
    for stem, flags in jobs.items():
        code, text = helps[stem]
        assert code == 0, f"jobs/{stem}.py --help: exit {code}\n{text[-2000:]}"
        missing = [f for f in flags if f not in text]
        assert not missing, f"jobs/{stem}.py --help does not know {missing}"
    for script in scripts:
        path = REPO / "jobs" / script
        assert path.is_file() and path.stat().st_mode & 0o111, script
        assert subprocess.run(["bash", "-n", str(path)]).returncode == 0, script
