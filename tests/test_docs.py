"""Every fenced Python and shell block of README.md and docs/*.md runs as a reader would run it.

A block that drifts from the code fails here, not in a reader's hands. Each page runs in a process of its own
(forked, so registrations, the working folder and environment variables of one page never reach another) in a
fresh temporary folder that stands in for the repository's root (``examples/``, ``benchmarks/`` and ``tests/``
are linked in, read-only in spirit); its blocks run in order. Python blocks run with ``exec``, each in a fresh
namespace; shell blocks run command by command: ``fusion-adapter ...`` through :func:`fusion_adapter.cli.main`
(exit status 0 expected), ``python FILE ...`` in a subprocess, leading ``NAME=value`` words as environment.

Markers: an HTML comment (invisible on the rendered page) ending on the line right before a block says how the
block is tested:

``<!-- needs: WHAT; test with: SUBSTITUTIONS -->``
    The block needs the reader's own files (WHAT says which). The test runs it with SUBSTITUTIONS, words split as
    a shell splits them: ``OLD -> NEW`` replaces text of the block (OLD must occur), ``PATH=@fixture`` lays out a
    stand-in at PATH in the page's folder (see :data:`FIXTURES`: a synthetic render, a tiny adapter, results),
    ``continues`` runs a Python block in the namespace the previous Python block of the page left.
``<!-- test with: SUBSTITUTIONS (why) -->``
    The block needs nothing of the reader's, but the test changes it (a smaller preset, so the suite stays fast);
    a closing parenthesis may say why.
``<!-- not run: WHY -->``
    The block is not run (hours of training, another project's checkout or toolkit, a command that writes into
    the package): its Python is compiled and its ``fusion-adapter`` commands are parsed by the command's parser,
    ``python FILE`` must name an existing file and ``make TARGET`` must be a target (``make -n``).

Blocks of other languages (toml, yaml, ini, text, untyped) are not run. ``python tests/test_docs.py`` lists
every block with its marker.
"""

from __future__ import annotations

import contextlib
import io
import multiprocessing
import os
import re
import shlex
import shutil
import subprocess
import sys
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PAGES = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]
PYTHON = ("python", "py")
SHELL = ("bash", "sh", "shell", "console")
LINKED = ("examples", "benchmarks", "tests")  # the page folder stands in for the repository's root
PAGE_TIMEOUT_S = 600

FENCE = re.compile(r"^(?P<indent> *)```(?P<lang>[\w+-]*)\s*$")
MARKER = re.compile(r"<!--\s*(?P<kind>needs|test with|not run)\s*:(?P<body>.*?)-->\s*$", re.DOTALL)


@dataclass
class Block:
    """One fenced block: where it is, its language and code, and how its marker says to test it."""

    page: Path
    line: int  # of the opening fence, 1-based
    lang: str
    code: str
    kind: str = "run"  # run | needs | test with | not run
    why: str = ""
    replacements: list[tuple[str, str]] = field(default_factory=list)
    fixtures: dict[str, str] = field(default_factory=dict)  # path in the page folder -> fixture name
    continues: bool = False

    @property
    def where(self) -> str:
        page = self.page.relative_to(REPO) if self.page.is_relative_to(REPO) else self.page
        return f"{page}:{self.line}"

    @property
    def runnable(self) -> bool:
        return self.lang in PYTHON + SHELL

    def prepared(self) -> str:
        """The code as the test runs it: every replacement applied (each must still match the block)."""
        code = self.code
        for old, new in self.replacements:
            if old not in code:
                raise AssertionError(f"{self.where}: its marker replaces {old!r}, which the block no longer holds")
            code = code.replace(old, new)
        return code


def _marker(lines: list[str], fence: int) -> re.Match | None:
    """The marker comment ending on the line before ``fence`` (0-based), if any."""
    end = fence - 1
    if end < 0 or not lines[end].rstrip().endswith("-->"):
        return None
    start = end
    while start >= 0 and "<!--" not in lines[start]:
        start -= 1
    return MARKER.fullmatch("\n".join(lines[start : end + 1]).strip()) if start >= 0 else None


def _substitutions(block: Block, text: str) -> None:
    """Read a marker's ``OLD -> NEW``, ``PATH=@fixture`` and ``continues`` words into ``block``; a closing
    ``(reason)`` says why the test changes the block."""
    reason = re.search(r"\s*\((?P<why>[^()]*)\)\s*$", text)
    if reason is not None:
        block.why = (f"{block.why}; " if block.why else "") + reason["why"].strip()
        text = text[: reason.start()]
    words = shlex.split(text)
    index = 0
    while index < len(words):
        word = words[index]
        if index + 1 < len(words) and words[index + 1] == "->":
            if index + 2 >= len(words):
                raise AssertionError(f"{block.where}: '{word} ->' in its marker lacks the replacement")
            block.replacements.append((word, words[index + 2]))
            index += 3
            continue
        if word == "continues":
            block.continues = True
        elif "=@" in word:
            path, name = word.split("=@", 1)
            if name not in FIXTURES:
                raise AssertionError(f"{block.where}: unknown fixture @{name}; known: {', '.join(sorted(FIXTURES))}")
            block.fixtures[path] = name
        else:
            raise AssertionError(
                f"{block.where}: cannot read {word!r} in its marker; write 'OLD -> NEW', 'PATH=@fixture' or 'continues'"
            )
        index += 1


def parse_page(page: Path) -> list[Block]:
    """Every fenced block of a markdown page, with its marker read."""
    lines = page.read_text(encoding="utf-8").splitlines()
    blocks, index = [], 0
    while index < len(lines):
        opening = FENCE.match(lines[index])
        if not opening:
            index += 1
            continue
        indent, body, end = len(opening["indent"]), [], index + 1
        while end < len(lines) and not re.match(r"^ *```\s*$", lines[end]):
            body.append(lines[end][indent:] if lines[end][:indent].strip() == "" else lines[end])
            end += 1
        block = Block(page, index + 1, opening["lang"].lower(), "\n".join(body) + "\n")
        marker = _marker(lines, index)
        if marker is not None:
            block.kind, text = marker["kind"], " ".join(marker["body"].split())
            if block.kind == "needs":
                what, sep, subs = text.partition("; test with:")
                if not sep:
                    raise AssertionError(f"{block.where}: a needs marker says '...; test with: SUBSTITUTIONS'")
                block.why = what.strip()
                _substitutions(block, subs)
            elif block.kind == "test with":
                _substitutions(block, text)
            else:
                block.why = text
        blocks.append(block)
        index = end + 1
    return blocks


# ----------------------------------------------------------------------------------------------- fixtures
def _render(root: Path, preset: str, classes: list[str] | None = None) -> Path:
    from fusion_adapter.data.synthetic import render_benchmark

    render_benchmark(root, preset=preset, seed=0, classes=classes, workers=1, progress=False)
    return root


def _tiny_adapter(root: Path) -> Path:
    from tests.helpers import save_tiny_fused_adapter

    return save_tiny_fused_adapter(root / "adapter")


def _depth_adapter(root: Path) -> Path:
    import torch

    import fusion_adapter as fa
    from tests.helpers import TINY_ADAPTER_OPTIONS

    torch.manual_seed(0)
    side = fa.side_branches.create("depth_tiny", pretrained=True)
    adapter = fa.FeatureFusionAdapter.for_tracker("tomp_tiny", side, **TINY_ADAPTER_OPTIONS)
    return fa.save_adapter(root / "adapter", adapter, tracker="tomp_tiny", side=side)


def _results(root: Path, dataset) -> Path:
    """tomp_tiny's results (boxes, times, confidences, records) on ``dataset``."""
    import fusion_adapter as fa

    fa.eval.run_tracker(fa.trackers.create_tracker("tomp_tiny", pretrained=True), dataset, root, progress=False)
    return root


def _onnx_side(path: Path) -> Path:
    import numpy as np

    from tests.test_side_onnx_module import _conv_model

    _conv_model(
        path, np.random.default_rng(0).standard_normal((4, 3, 3, 3)).astype(np.float32), in_shape=["N", "H", "W"]
    )
    return path


def _got10k(root: Path, fixtures: Fixtures) -> Path:
    from tests.test_integrations_got10k import _got10k_val

    _got10k_val(fixtures.get("totb"), root)
    return root


#: name -> how to build it (in a folder of its own, once per test session); ``PATH=@name`` copies it to PATH.
FIXTURES: dict[str, Callable[[Path, Fixtures], Path]] = {
    # the 'tiny' synthetic TOTB-layout benchmark, 1 sequence of 6-8 frames per class, of two training classes
    # (totem-train), two test classes (totem-test) and one opaque class: where a page names the reader's TOTB copy
    "totb": lambda root, fixtures: _render(root, "tiny", ["Beaker", "GlassBall", "Bulb", "WineGlass", "OpaqueBall"]),
    # the 'rgbd-camo-tiny' synthetic RGB-D benchmark (DepthTrack's layout): where a page names DepthTrack / CDTB
    "rgbd": lambda root, fixtures: _render(root, "rgbd-camo-tiny"),
    # 'tomp-pretrain-mini' cut to one class at the 'tiny' size: tomp_tiny's own training sequences
    "pretrain": lambda root, fixtures: _render(root, "tiny", ["OpaqueBall"]),
    # an untrained tomp_tiny + trans2seg_tiny adapter folder (fa.save_adapter): where a page names a trained one
    "adapter": lambda root, fixtures: _tiny_adapter(root),
    # an untrained tomp_tiny + depth_tiny adapter folder: a trained RGB-D adapter
    "depth-adapter": lambda root, fixtures: _depth_adapter(root),
    # tomp_tiny's results on @totb's totem-test sequences: a folder of results
    "results": lambda root, fixtures: _results(root, _data().load_totb(fixtures.get("totb"), split="totem-test")),
    # tomp_tiny's results on @rgbd (boxes and confidences): results for the long-term metric
    "rgbd-results": lambda root, fixtures: _results(root, _data().load_depthtrack(fixtures.get("rgbd"))),
    # the 'rgbt-tiny' synthetic RGB-T benchmark, in LasHeR's layout: where a page names LasHeR
    "lasher": lambda root, fixtures: _render(root, "rgbt-tiny"),
    "lasher-results": lambda root, fixtures: _results(root, _data().load_lasher(fixtures.get("lasher"))),
    # one 3-frame sequence 'seqA' in RGBT234's layout (tests/test_eval_rgbt.py), and tomp_tiny's results on it
    "rgbt234": lambda root, fixtures: __import__("tests.test_eval_rgbt", fromlist=["x"]).write_rgbt_benchmark(
        root, "rgbt234"
    ),
    "rgbt234-results": lambda root, fixtures: _results(root, _data().load_rgbt234(fixtures.get("rgbt234"))),
    # an ONNX file of one stride-2 convolution (tests/test_side_onnx_module.py): where a page names your ONNX network
    "onnx-side": lambda root, fixtures: _onnx_side(root / "side.onnx"),
    # @totb laid out as GOT-10k's val subset (tests/test_integrations_got10k.py): where a page names GOT-10k
    "got10k": _got10k,
    # tests/data/demo-tiny.toml: the demo's recipe sized for the 'tiny' preset
    "tiny-recipe": lambda root, fixtures: REPO / "tests" / "data" / "demo-tiny.toml",
    # tests/data/demo-rgbd-tiny.toml: the RGB-D demo's recipe sized for 'rgbd-camo-tiny'
    "rgbd-tiny-recipe": lambda root, fixtures: REPO / "tests" / "data" / "demo-rgbd-tiny.toml",
}


def _data():
    import fusion_adapter as fa

    return fa.data


class Fixtures:
    """The stand-ins of a test session, each built once when a page first asks for it."""

    def __init__(self, base: Path) -> None:
        self.base, self.built = base, {}

    def get(self, name: str) -> Path:
        if name not in self.built:
            folder = self.base / name
            folder.mkdir(parents=True, exist_ok=True)
            self.built[name] = FIXTURES[name](folder, self)
        return self.built[name]

    def lay_out(self, block: Block, folder: Path) -> None:
        for relative, name in block.fixtures.items():
            source, target = self.get(name), folder / relative
            if target.exists():
                continue
            target.parent.mkdir(parents=True, exist_ok=True)
            if source.is_dir():
                shutil.copytree(source, target)
            else:
                shutil.copy2(source, target)


# ----------------------------------------------------------------------------------------------- running
def _logical_lines(code: str) -> list[str]:
    """Shell lines with backslash continuations joined."""
    joined, pending = [], ""
    for line in code.splitlines():
        if line.rstrip().endswith("\\"):
            pending += line.rstrip()[:-1] + " "
            continue
        joined.append(pending + line)
        pending = ""
    if pending:
        joined.append(pending)
    return [line for line in joined if line.strip() and not line.lstrip().startswith("#")]


def _split_command(line: str) -> tuple[dict[str, str], list[str]]:
    """(environment assignments, argv) of one shell line; comments removed."""
    lexer = shlex.shlex(line, posix=True, punctuation_chars=False)
    lexer.whitespace_split, lexer.commenters = True, "#"
    words = list(lexer)
    env = {}
    while words and re.fullmatch(r"[A-Z_][A-Z0-9_]*=.*", words[0]):
        name, _, value = words.pop(0).partition("=")
        env[name] = value
    return env, words


def _fusion_adapter_argv(argv: list[str]) -> list[str] | None:
    """The arguments of a fusion-adapter command line (also ``python -m fusion_adapter.cli``, torchrun's)."""
    if argv and Path(argv[0]).name == "fusion-adapter":
        return argv[1:]
    if "-m" in argv and argv.index("-m") + 1 < len(argv) and argv[argv.index("-m") + 1] == "fusion_adapter.cli":
        return argv[argv.index("-m") + 2 :]
    return None


def _run_shell(block: Block, code: str, parse_only: bool) -> None:
    from fusion_adapter.cli import COMMANDS, build_parser, main

    for line in _logical_lines(code):
        env, argv = _split_command(line)
        arguments = _fusion_adapter_argv(argv)
        if arguments is not None:
            if parse_only:
                command = next((a for a in arguments if a in COMMANDS), None)
                try:
                    build_parser(command).parse_args(arguments)
                except SystemExit as stopped:
                    raise AssertionError(f"{block.where}: `{line.strip()}` does not parse ({stopped})") from None
                continue
            with _environment(env):
                status = main(arguments)
            if status != 0:
                raise AssertionError(f"{block.where}: `{line.strip()}` exited with {status}")
        elif argv and Path(argv[0]).name.startswith("python"):
            script = next((a for a in argv[1:] if a.endswith(".py")), None)
            if parse_only:
                ours = script is not None and Path(script).parts[0] in LINKED  # another project's script: unchecked
                if ours and not (REPO / script).is_file():
                    raise AssertionError(f"{block.where}: `{line.strip()}` names {script}, which does not exist")
                continue
            done = subprocess.run(
                [sys.executable, *argv[1:]], env={**os.environ, **env}, capture_output=True, text=True
            )
            if done.returncode != 0:
                raise AssertionError(f"{block.where}: `{line.strip()}` exited with {done.returncode}:\n{done.stderr}")
        elif argv and argv[0] == "make":
            done = subprocess.run(["make", "-n", "-C", str(REPO), *argv[1:]], capture_output=True, text=True)
            if done.returncode != 0:
                raise AssertionError(f"{block.where}: `{line.strip()}` is not a make target: {done.stderr}")
            if not parse_only:
                raise AssertionError(f"{block.where}: make targets take minutes; mark the block 'not run'")
        elif not parse_only:
            raise AssertionError(
                f"{block.where}: the test cannot run `{line.strip()}`; mark the block <!-- not run: why -->"
            )


@contextlib.contextmanager
def _environment(env: dict[str, str]):
    before = {name: os.environ.get(name) for name in env}
    os.environ.update(env)
    try:
        yield
    finally:
        for name, value in before.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value


def run_page(blocks: list[Block], folder: Path, fixtures: Fixtures) -> None:
    """Run every block of one page in order inside ``folder`` (raises AssertionError naming the failing block)."""
    folder.mkdir(parents=True, exist_ok=True)
    os.chdir(folder)
    for name in LINKED:
        (folder / name).symlink_to(REPO / name)
    namespace: dict = {}
    for block in blocks:
        if not block.runnable:
            continue
        code = block.prepared()
        fixtures.lay_out(block, folder)
        parse_only = block.kind == "not run"
        try:
            if block.lang in PYTHON:
                compiled = compile(code, block.where, "exec")
                if not parse_only:
                    if not block.continues:
                        namespace = {"__name__": "__main__"}
                    exec(compiled, namespace)  # noqa: S102 - the documentation's own code
            else:
                _run_shell(block, code, parse_only)
        except AssertionError:
            raise
        except BaseException as exc:  # SystemExit too: a block must not end the page
            raise AssertionError(f"{block.where} failed:\n{traceback.format_exc()}") from exc


def _page_process(blocks: list[Block], folder: Path, fixtures: Fixtures, pipe) -> None:
    import torch

    torch.set_num_threads(1)
    output = io.StringIO()
    try:
        with contextlib.redirect_stdout(output), contextlib.redirect_stderr(output):
            run_page(blocks, folder, fixtures)
    except AssertionError as exc:
        pipe.send(f"{exc}\n--- output of the page so far (last 3000 characters):\n{output.getvalue()[-3000:]}")
    else:
        pipe.send(None)
    finally:
        pipe.close()


@pytest.fixture(scope="module")
def fixtures(tmp_path_factory) -> Fixtures:
    return Fixtures(tmp_path_factory.mktemp("docs-fixtures"))


@pytest.mark.parametrize("page", PAGES, ids=[str(p.relative_to(REPO)) for p in PAGES])
def test_every_block_of_the_page_runs(page: Path, fixtures: Fixtures, tmp_path) -> None:
    blocks = parse_page(page)
    for block in blocks:  # what a page needs is built here, once, before its process starts
        for name in block.fixtures.values():
            fixtures.get(name)
    receiver, sender = multiprocessing.Pipe(duplex=False)
    process = multiprocessing.get_context("fork").Process(
        target=_page_process, args=(blocks, tmp_path, fixtures, sender)
    )
    process.start()
    sender.close()
    if not receiver.poll(PAGE_TIMEOUT_S):
        process.kill()
        pytest.fail(f"{page.name}: its blocks ran longer than {PAGE_TIMEOUT_S} s")
    message = receiver.recv()
    process.join()
    if message is not None:
        pytest.fail(message, pytrace=False)


def test_markers_are_read_as_written(tmp_path) -> None:
    page = tmp_path / "page.md"
    page.write_text(
        "text\n<!-- needs: your TOTB copy; test with: data/TOTB=@totb 'tomp50' -> 'tomp_tiny' continues -->\n"
        "```python\nx = 'tomp50'\n```\n\n<!-- not run:\n  takes a day -->\n```bash\nfusion-adapter list\n```\n"
        "```toml\na = 1\n```\n"
    )
    needs, skipped, toml = parse_page(page)
    assert (needs.kind, needs.why, needs.fixtures, needs.replacements, needs.continues) == (
        "needs", "your TOTB copy", {"data/TOTB": "totb"}, [("tomp50", "tomp_tiny")], True)  # fmt: skip
    assert needs.prepared() == "x = 'tomp_tiny'\n" and needs.line == 3
    assert (skipped.kind, skipped.why, skipped.lang) == ("not run", "takes a day", "bash")
    assert not toml.runnable
    needs.replacements.append(("gone", "x"))
    with pytest.raises(AssertionError, match="no longer holds"):
        needs.prepared()


def _listing() -> str:
    rows = []
    for page in PAGES:
        for block in parse_page(page):
            if not block.runnable:
                continue
            how = {
                "run": "runs as written",
                "test with": "runs, the test changes",
                "needs": "needs",
                "not run": "not run",
            }
            detail = block.why
            if block.kind in ("needs", "test with"):
                subs = [f"{o!r} -> {n!r}" for o, n in block.replacements]
                subs += [f"{p}=@{f}" for p, f in block.fixtures.items()] + ["continues"] * block.continues
                detail = f"{block.why}; with {', '.join(subs)}" if block.why else f"with {', '.join(subs)}"
            rows.append(f"{block.where} [{block.lang}] {how[block.kind]}{': ' + detail if detail else ''}")
    return "\n".join(rows)


if __name__ == "__main__":
    print(_listing())


def test_a_block_that_drifts_from_the_code_fails_naming_its_line(tmp_path, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)  # run_page moves into the page folder; this gives the test's folder back after
    page = tmp_path / "page.md"
    page.write_text("```python\nimport fusion_adapter as fa\nfa.trackers.get('tomp_tiny')\n```\n\n"
                    "```bash\nfusion-adapter list --no-such-option\n```\n")  # fmt: skip
    folder = tmp_path / "run"
    folder.mkdir()
    with pytest.raises(AssertionError, match=r"(?s)page.md:6 failed:.*SystemExit: 2"):
        run_page(parse_page(page), folder, Fixtures(tmp_path / "fixtures"))
    page.write_text("<!-- not run: a server -->\n```bash\nfusion-adapter vot --no-such-option\n```\n")
    with pytest.raises(AssertionError, match=r"page.md:2: `fusion-adapter vot --no-such-option` does not parse"):
        run_page(parse_page(page), tmp_path / "run2", Fixtures(tmp_path / "fixtures"))
