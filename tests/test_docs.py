"""The user's documents: every code example runs, every relative link resolves.

The rules (written for the docs' authors in ``docs/development.md``):

- Every fenced block marked ```` ```sh ```` or ```` ```python ```` in ``docs/**/*.md`` and
  ``README.md`` is run; ```` ```console ````, ```` ```text ````, ```` ```json ````,
  ```` ```toml ```` and the rest are shown only (file contents, printed output).
- A block whose first line is ``# not run: REASON`` is shown only (it needs a real CMM
  or camera); the reason is printed in the docs, so the reader sees it.
- The blocks of one page run in order in one temporary folder (a block may use what
  an earlier block of its page wrote).  The folder holds the checkout's data folders
  (``collision/``, ``models/``, ``calibration/``) and ``demo-out/``, the output of
  ``docs/demo.md``'s own ``cmmvision demo`` block (run first, once).
- ``sh`` blocks run in bash with ``set -eo pipefail``: every command must exit 0,
  except a line ending in ``# exit N`` (after an optional explanation such as
  ``# exit 1: a collision``), which must exit exactly N.  ``cmmvision`` and
  ``python`` are this interpreter's.  Whatever a block leaves running is ended.
- ``python`` blocks run as scripts with this interpreter in the page's folder.
"""

from __future__ import annotations

import os
import re
import shlex
import signal
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
PAGES = sorted(DOCS.rglob("*.md")) + [ROOT / "README.md"]
RUN_LANGS = {"sh", "python"}
NOT_RUN = "# not run:"
#: An HTML comment (invisible on the page) before a block of printed output: each of
#: its lines (but "...") must be in what the last run block before it printed.
OUTPUT_MARK = "<!-- output -->"
#: Blocks shown but not run (a real CMM or camera); the docs keep these few.
MAX_NOT_RUN = 10
DATA_FOLDERS = ("collision", "models", "calibration")
DEMO_PAGE = DOCS / "demo.md"
BLOCK_TIMEOUT_S = 240

_FENCE = re.compile(r"^(?P<indent>[ \t]*)(?P<fence>`{3,}|~{3,})\s*(?P<info>[^`]*?)\s*$")
_EXIT = re.compile(r"#\s*exit\s+(?P<code>\d+)\b[^#]*$")


@dataclass(frozen=True)
class Block:
    """One fenced code block of a page."""

    page: Path
    line: int          # 1-based line of the opening fence
    lang: str
    text: str
    is_output: bool = False   # preceded by OUTPUT_MARK: what the run block before it prints

    @property
    def runs(self) -> bool:
        return self.lang in RUN_LANGS and not self.text.lstrip().startswith(NOT_RUN)

    @property
    def where(self) -> str:
        return f"{_rel(self.page)}:{self.line}"


def _rel(path: Path) -> str:
    """A page's name for messages: relative to the checkout when it is in it."""
    try:
        return str(path.relative_to(ROOT))
    except ValueError:
        return str(path)


def read_blocks(page: Path) -> list[Block]:
    """The fenced code blocks of a Markdown page, in order (indented ones too)."""
    blocks: list[Block] = []
    lines = page.read_text(encoding="utf-8").splitlines()
    i = 0
    while i < len(lines):
        m = _FENCE.match(lines[i])
        if not m:
            i += 1
            continue
        indent, fence = m["indent"], m["fence"]
        lang = m["info"].split()[0].lower() if m["info"] else ""
        body: list[str] = []
        j = i + 1
        while j < len(lines):
            close = _FENCE.match(lines[j])
            if (close and close["fence"][0] == fence[0] and len(close["fence"]) >= len(fence)
                    and not close["info"]):
                break
            text = lines[j]
            body.append(text[len(indent):] if text.startswith(indent) else text.lstrip())
            j += 1
        else:
            raise AssertionError(f"{_rel(page)}:{i + 1}: unclosed code fence")
        before = next((t.strip() for t in reversed(lines[:i]) if t.strip()), "")
        blocks.append(Block(page, i + 1, lang, "\n".join(body) + "\n",
                            before == OUTPUT_MARK))
        i = j + 1
    return blocks


def shell_script(block: Block) -> str:
    """The bash script of an ``sh`` block: ``# exit N`` lines checked for exactly N."""
    joined: list[tuple[int, str]] = []
    pending = ""
    start = 0
    for k, line in enumerate(block.text.splitlines(), start=block.line + 1):
        if not pending:
            start = k
        if line.rstrip().endswith("\\"):
            pending += line.rstrip()[:-1] + " "
            continue
        joined.append((start, pending + line))
        pending = ""
    if pending:
        joined.append((start, pending))
    out = ["set -eo pipefail"]
    for lineno, line in joined:
        m = _EXIT.search(line)
        if m and line[:m.start()].strip():
            code = int(m["code"])
            command = line[:m.start()]
            where = f"{_rel(block.page)}:{lineno}"
            out.append(f"__rc=0; {command} || __rc=$?; if [ \"$__rc\" -ne {code} ]; then "
                       f"echo {shlex.quote(where)}\": expected exit {code}, got $__rc\" >&2; "
                       f"exit 99; fi")
        else:
            out.append(line)
    return "\n".join(out) + "\n"


def _tools(tmp: Path) -> dict[str, str]:
    """Environment for the blocks: this interpreter as ``python`` and ``cmmvision``."""
    bin_dir = tmp / ".doc-bin"
    bin_dir.mkdir(exist_ok=True)
    for name, target in (("python", f'exec {shlex.quote(sys.executable)} "$@"'),
                         ("python3", f'exec {shlex.quote(sys.executable)} "$@"'),
                         ("cmmvision", f'exec {shlex.quote(sys.executable)} -m cmmvision "$@"')):
        shim = bin_dir / name
        shim.write_text(f"#!/bin/sh\n{target}\n")
        shim.chmod(0o755)
    env = dict(os.environ)
    env["PATH"] = f"{bin_dir}{os.pathsep}{env.get('PATH', '')}"
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"]
                                     if env.get("PYTHONPATH") else "")
    env["OMP_NUM_THREADS"] = env.get("OMP_NUM_THREADS", "1")
    env.pop("DISPLAY", None)
    env.pop("WAYLAND_DISPLAY", None)
    return env


class BlockFailed(Exception):
    """A block exited with the wrong code, or ran too long (the message says which)."""


def run_block(block: Block, cwd: Path, env: dict[str, str]) -> str:
    """Run one block in ``cwd``; its output, or :class:`BlockFailed` when it fails."""
    if block.lang == "sh":
        cmd = ["bash", "-c", shell_script(block)]
    else:
        script = cwd / f".doc-block-{block.line}.py"
        script.write_text(block.text)
        cmd = [sys.executable, str(script)]
    proc = subprocess.Popen(cmd, cwd=cwd, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, start_new_session=True)
    try:
        out, _ = proc.communicate(timeout=BLOCK_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        out, _ = proc.communicate()
        raise BlockFailed(f"{block.where}: still running after {BLOCK_TIMEOUT_S} s\n"
                          f"{out[-4000:]}") from None
    finally:
        try:                                   # whatever the block left in the background
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    if proc.returncode != 0:
        raise BlockFailed(f"{block.where}: exit {proc.returncode}\n--- block ---\n{block.text}"
                          f"--- output (last 4000 characters) ---\n{out[-4000:]}")
    return out


def _squeeze(text: str) -> str:
    return " ".join(text.split())


def check_output(shown: Block, printed: str | None) -> None:
    """Every line of a marked output block (but "...") is in what its run block printed."""
    if printed is None:
        raise BlockFailed(f"{shown.where}: an output block with no run block before it")
    have = _squeeze(printed)
    missing = [t for t in shown.text.splitlines()
               if t.strip() and t.strip() != "..." and _squeeze(t) not in have]
    if missing:
        raise BlockFailed(f"{shown.where}: the page shows output the command no longer "
                          f"prints:\n" + "\n".join(missing) + f"\n--- it printed ---\n"
                          f"{printed[-4000:]}")


def _page_dir(tmp: Path, demo_out: Path | None) -> Path:
    for name in DATA_FOLDERS:
        if (ROOT / name).is_dir():
            (tmp / name).symlink_to(ROOT / name, target_is_directory=True)
    if demo_out is not None:
        (tmp / "demo-out").symlink_to(demo_out, target_is_directory=True)
    return tmp


def run_page(page: Path, tmp: Path, demo_out: Path | None) -> int:
    """Run a page's blocks in order in ``tmp``; the number run."""
    cwd = _page_dir(tmp, demo_out)
    env = _tools(tmp)
    ran = 0
    printed: str | None = None
    for block in read_blocks(page):
        if block.runs:
            printed = run_block(block, cwd, env)
            ran += 1
        elif block.is_output:
            check_output(block, printed)
    return ran


@pytest.fixture(scope="module")
def demo_out(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``docs/demo.md``'s blocks, run once; their ``demo-out/`` serves every other page."""
    tmp = tmp_path_factory.mktemp("doc-demo")
    try:
        ran = run_page(DEMO_PAGE, tmp, None)
    except BlockFailed as exc:
        pytest.fail(str(exc))
    out = tmp / "demo-out"
    assert ran > 0 and (out / "calibration.json").is_file(), (
        "docs/demo.md must run `cmmvision demo ... --out demo-out`: the other pages use it")
    return out


def _page_id(page: Path) -> str:
    return str(page.relative_to(ROOT))


RUN_PAGES = [p for p in PAGES if p != DEMO_PAGE and any(b.runs for b in read_blocks(p))]
#: Pages run side by side (their commands are separate processes; the machine has 2 cores).
WORKERS = 2
#: A page whose examples listen on a fixed port (they would clash if run side by side).
_FIXED_PORT = re.compile(r"--port \d|--listen \S+:\d")


@pytest.fixture(scope="module")
def page_results(request: pytest.FixtureRequest, demo_out: Path,
                 tmp_path_factory: pytest.TempPathFactory
                 ) -> dict[Path, tuple[int, str | None, float]]:
    """The selected pages' blocks, WORKERS pages at a time: (blocks run, failure, seconds)."""
    selected = [item.callspec.params["page"] for item in request.session.items
                if getattr(item, "originalname", "") == "test_docs_page_examples_run"]

    def one(page: Path) -> tuple[int, str | None, float]:
        tmp = tmp_path_factory.mktemp("doc-" + page.stem)
        t0 = time.monotonic()
        try:
            return run_page(page, tmp, demo_out), None, time.monotonic() - t0
        except BlockFailed as exc:
            return 0, str(exc), time.monotonic() - t0
    # pages that listen on fixed ports run one after another, the rest side by side
    fixed = [p for p in selected if _FIXED_PORT.search(p.read_text(encoding="utf-8"))]
    rest = [p for p in selected if p not in fixed]
    with ThreadPoolExecutor(WORKERS) as pool:
        in_turn = pool.submit(lambda: [one(p) for p in fixed])
        results = dict(zip(rest, pool.map(one, rest)))
        results.update(zip(fixed, in_turn.result()))
    return results


def test_docs_demo_page_runs(demo_out: Path) -> None:
    assert (demo_out / "summary.json").is_file()
    assert (demo_out / "guard-log.jsonl").is_file()


@pytest.mark.parametrize("page", RUN_PAGES, ids=_page_id)
def test_docs_page_examples_run(page: Path, page_results: dict[Path, tuple[int, str | None, float]]
                                ) -> None:
    ran, failure, _ = page_results[page]
    if failure is not None:
        pytest.fail(failure)
    assert ran > 0


def test_docs_not_run_blocks_are_few_and_say_why() -> None:
    shown = [b for p in PAGES for b in read_blocks(p)
             if b.lang in RUN_LANGS and not b.runs]
    for b in shown:
        reason = b.text.lstrip().splitlines()[0][len(NOT_RUN):].strip()
        assert len(reason) >= 10, f"{b.where}: '# not run:' needs a reason"
    assert len(shown) <= MAX_NOT_RUN, [b.where for b in shown]


def test_docs_have_examples_that_run() -> None:
    runs = [b for p in PAGES for b in read_blocks(p) if b.runs]
    assert len(runs) >= 20
    assert any(b.page == ROOT / "README.md" for b in runs)


def test_docs_shell_exit_lines_are_checked(tmp_path: Path) -> None:
    page = tmp_path / "p.md"
    page.write_text("```sh\nfalse  # exit 1: fails on purpose\ntrue\n```\n"
                    "```sh\ntrue  # exit 1\n```\n```sh\nfalse\n```\n")
    good, wrong_code, fails = read_blocks(page)
    env = _tools(tmp_path)
    run_block(good, tmp_path, env)
    with pytest.raises(BlockFailed, match=r"p.md:6: expected exit 1, got 0"):
        run_block(wrong_code, tmp_path, env)
    with pytest.raises(BlockFailed, match=r"p.md:8: exit 1"):
        run_block(fails, tmp_path, env)


def test_docs_output_blocks_are_compared(tmp_path: Path) -> None:
    page = tmp_path / "p.md"
    page.write_text("```sh\nprintf 'a  b\\nc\\n'\n```\n\n<!-- output -->\n```text\na b\n...\n```\n"
                    "<!-- output -->\n```text\nd\n```\n")
    run, good, bad = read_blocks(page)
    assert good.is_output and bad.is_output and not run.is_output
    printed = run_block(run, tmp_path, _tools(tmp_path))
    check_output(good, printed)
    with pytest.raises(BlockFailed, match="no longer prints:\nd\n"):
        check_output(bad, printed)


def test_docs_fences_parse_nested_and_indented(tmp_path: Path) -> None:
    page = tmp_path / "p.md"
    page.write_text("- item\n\n    ```sh\n    echo a \\\n      b  # exit 0\n    ```\n\n"
                    "````text\n```sh\nnot a block\n```\n````\n"
                    "```python\n# not run: needs a real CMM on the network\nimport x\n```\n")
    sh, text, py = read_blocks(page)
    assert (sh.lang, text.lang, py.lang) == ("sh", "text", "python")
    assert sh.text == "echo a \\\n  b  # exit 0\n"
    assert "not a block" in text.text and not text.runs
    assert not py.runs
    script = shell_script(sh)
    assert "echo a    b" in script and "expected exit 0" in script


# ---------------------------------------------------------------- links

_LINK = re.compile(r"(?<!\!)\[[^\]]*\]\((?P<target>[^)\s]+)(?:\s+\"[^\"]*\")?\)")
_IMAGE = re.compile(r"!\[[^\]]*\]\((?P<target>[^)\s]+)\)")
_ANCHOR_STRIP = re.compile(r"[^\w\- ]")


def _without_fences(page: Path) -> str:
    text = page.read_text(encoding="utf-8")
    return re.sub(r"(?ms)^([ \t]*)(`{3,}|~{3,}).*?^\1\2[ \t]*$", "", text)


def _prose(page: Path) -> str:
    """The page without its code blocks and inline code (links there are not links)."""
    return re.sub(r"`[^`\n]*`", "", _without_fences(page))


def _anchors(page: Path) -> set[str]:
    """The heading anchors Python-Markdown's toc makes (lower case, spaces to '-')."""
    out = set()
    for line in _without_fences(page).replace("`", "").splitlines():
        m = re.match(r"^#{1,6}\s+(.*?)\s*(?:\{#(?P<id>[\w-]+)\})?\s*$", line)
        if m:
            if m["id"]:
                out.add(m["id"])
            slug = _ANCHOR_STRIP.sub("", m[1]).strip().lower()
            out.add(re.sub(r"[-\s]+", "-", slug))
    return out


def _links(page: Path) -> list[str]:
    prose = _prose(page)
    return [m["target"] for rx in (_LINK, _IMAGE) for m in rx.finditer(prose)]


@pytest.mark.parametrize("page", PAGES, ids=_page_id)
def test_docs_relative_links_resolve(page: Path) -> None:
    bad = []
    for target in _links(page):
        if re.match(r"^[a-z][a-z0-9+.-]*:", target) or target.startswith("//"):
            continue                     # http:, https:, mailto:
        path, _, anchor = target.partition("#")
        dest = page if not path else (page.parent / path).resolve()
        if not dest.exists():
            bad.append(f"{target}: no such file")
            continue
        if anchor and dest.suffix == ".md" and anchor not in _anchors(dest):
            bad.append(f"{target}: no heading #{anchor} in {dest.relative_to(ROOT)}")
    assert not bad, f"{page.relative_to(ROOT)}: " + "; ".join(bad)


def test_docs_link_check_finds_broken_links(tmp_path: Path) -> None:
    (tmp_path / "a.md").write_text("# Top part\n[ok](b.md#second-one) [bad](c.md) "
                                   "[anchor](b.md#nope) `[code](x.md)`\n")
    (tmp_path / "b.md").write_text("## Second one\n")
    assert _links(tmp_path / "a.md") == ["b.md#second-one", "c.md", "b.md#nope"]
    assert _anchors(tmp_path / "b.md") == {"second-one"}


def test_docs_nothing_shipped_names_an_unshipped_reference() -> None:
    """No page, --help text or message cites the project's private notes."""
    names = ("FORMATS.md", "DESIGN.md", "IPPDME.md", "/work/shared")
    hits = []
    for folder in ("cmmvision", "docs", "calibration", "collision", "models"):
        for f in (ROOT / folder).rglob("*"):
            if f.suffix in {".py", ".md", ".toml", ".prg", ".txt"} and f.is_file():
                text = f.read_text(encoding="utf-8", errors="replace")
                hits += [f"{f.relative_to(ROOT)}: {n}" for n in names if n in text]
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    hits += [f"README.md: {n}" for n in names if n in text]
    assert not hits, hits


def test_docs_pages_are_in_the_site_nav() -> None:
    nav = (ROOT / "mkdocs.yml").read_text(encoding="utf-8")
    missing = [str(p.relative_to(DOCS)) for p in DOCS.rglob("*.md")
               if str(p.relative_to(DOCS)) not in nav]
    assert not missing, f"pages not in mkdocs.yml nav: {missing}"


def test_readme_is_short() -> None:
    assert len((ROOT / "README.md").read_text(encoding="utf-8").splitlines()) < 200
