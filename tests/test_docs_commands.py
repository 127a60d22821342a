"""Every command the documentation shows runs as written: the ```bash and ```python blocks of docs/**/*.md and
README.md are executed in page order, each page in a temporary folder, with this project's .venv/bin first on PATH.

Block rules (test_fences_follow_the_rules):
- ```bash: run with `bash -e -c` (a failing command fails the page, as it stops a reader's paste);
  ```python: exec'd in one interpreter per page group, one namespace per page (later blocks see earlier names).
- A block with `title="NAME"` is a file: its text is written to NAME in the page's folder, not run.
- A block that holds only snippet includes (`--8<-- "deploy/convert-array.sbatch"`) shows a repository file: the
  file must exist; its own tests run it (the deploy/ scripts: tests/convert/test_job_arrays.py and
  tests/train/runtime/test_many_nodes.py).
- Data blocks (toml, yaml, json, text, ...) are shown, not run, and may hold no command line.
- A ```bash block of `make TARGET` lines only (the set-up: `make install`, `make demo`) is run by CI: each target
  must be one `.ci/run` runs (it takes minutes, on a fresh clone, which is where it belongs).
No other fence language is allowed, so no block escapes the test.

Page directives (HTML comments, invisible on the site):
- `<!-- docs-test: continues PAGE -->`: run after PAGE, in PAGE's folder (the page says so to the reader too).
- `<!-- docs-test: stand-in NAME -->`: the test provides a local stand-in before the page runs: `HiVT-64.ckpt`
  (an official-named HiVT-64 state dict, the golden file's from ../shared/golden), `s3` (a local S3 server, moto,
  through AWS_ENDPOINT_URL, with the buckets the page names), or a path of this repository (copied into the page's
  folder, as a reader runs the page from a checkout: `examples/dataset-plugin`).
The one rewrite: `localhost:8000` and `--port 8000` get a free port per page group, so parallel runs never meet.

Prose is checked too: every `--flag` in inline code must be an option of some sp-* command (or of the other tools
named in OTHER_TOOLS), and every `python bench/<script>.py ...` command must name a script that exists with options
its argument parser declares (the benchmarks take minutes to an hour, so they are not run here).
"""

from __future__ import annotations

import concurrent.futures
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
DOCS = REPO / "docs"
BIN = Path(sys.executable).parent
GOLDEN_HIVT = REPO / ".." / "shared" / "golden" / "hivt64_official.pt"
RUN_LANGS = {"bash", "python"}
DATA_LANGS = {"toml", "yaml", "json", "text", "csv", "nginx", "ini"}
FENCE = re.compile(r"^(?P<indent>[ ]*)```(?P<info>[^\n`]*)\n(?P<body>.*?)^(?P=indent)```[ \t]*$", re.M | re.S)
DIRECTIVE = re.compile(r"<!--\s*docs-test:\s*(?P<kind>continues|stand-in)\s+(?P<arg>\S+)\s*-->")
INCLUDE = re.compile(r'^\s*--8<--\s+"(?P<path>[^"]+)"\s*$')
TITLE = re.compile(r'title="(?P<title>[^"]+)"')
COMMAND_LINE = re.compile(r"^\s*(\$ |sp-convert |sp-shards |sp-train |make |pip |python |torchrun |bash )")
MAKE_LINE = re.compile(r"^make (?P<targets>[a-z-]+(?: && make [a-z-]+)*)$")
CI_RUN = REPO / ".ci" / "run"
PAGE_TIMEOUT_S = 600
WORKERS = 2  # page groups at once: this machine has 2 cores


@dataclass
class Block:
    page: str  # relative to the repository
    line: int
    lang: str
    body: str
    title: str | None = None
    includes: list[str] = field(default_factory=list)

    @property
    def kind(self) -> str:
        if self.includes:
            return "include"
        if self.title:
            return "file"
        if self.lang == "bash" and self.make_targets():
            return "ci"
        return self.lang if self.lang in RUN_LANGS else "data"


    def make_targets(self) -> list[str]:
        """The targets of a block made only of `make TARGET` lines (comments aside), else []."""
        lines = [line.split("#")[0].strip() for line in self.body.splitlines()]
        lines = [line for line in lines if line]
        if not lines or not all(MAKE_LINE.match(line) for line in lines):
            return []
        return [target for line in lines for target in MAKE_LINE.match(line)["targets"].split(" && make ")]


@dataclass
class Page:
    path: Path
    blocks: list[Block]
    continues: str | None
    stand_ins: list[str]

    @property
    def name(self) -> str:
        return self.path.relative_to(REPO).as_posix()


def pages() -> list[Path]:
    return sorted(DOCS.rglob("*.md")) + [REPO / "README.md"]


def parse(path: Path) -> Page:
    text = path.read_text()
    rel = path.relative_to(REPO).as_posix()
    blocks = []
    for match in FENCE.finditer(text):
        indent = len(match["indent"])
        body = "\n".join(line[indent:] if line[:indent].strip() == "" else line
                         for line in match["body"].splitlines()) + "\n"
        info = match["info"].strip()
        lang = info.split()[0] if info else ""
        title = TITLE.search(info)
        lines = [line for line in body.splitlines() if line.strip()]
        includes = [INCLUDE.match(line)["path"] for line in lines] if lines and all(
            INCLUDE.match(line) for line in lines) else []
        blocks.append(Block(rel, text.count("\n", 0, match.start()) + 1, lang, body,
                            title["title"] if title else None, includes))
    continues, stand_ins = None, []
    for directive in DIRECTIVE.finditer(text):
        if directive["kind"] == "continues":
            continues = (path.parent / directive["arg"]).resolve().relative_to(REPO).as_posix()
        else:
            stand_ins.append(directive["arg"])
    return Page(path, blocks, continues, stand_ins)


def page_groups() -> dict[str, list[Page]]:
    """Pages chained by `continues`, each group in run order under the name of its first page."""
    parsed = {page.name: page for page in map(parse, pages())}
    def root(page: Page) -> str:
        seen = []
        while page.continues:
            if page.continues not in parsed or page.continues in seen:
                raise AssertionError(f"{page.name}: continues {page.continues}, which is no page (or a cycle)")
            seen.append(page.continues)
            page = parsed[page.continues]
        return page.name
    def depth(page: Page) -> int:
        return 0 if not page.continues else 1 + depth(parsed[page.continues])
    groups: dict[str, list[Page]] = {}
    for page in parsed.values():
        if any(block.kind in RUN_LANGS for block in page.blocks) or page.continues:
            groups.setdefault(root(page), []).append(page)
    for members in groups.values():
        members.sort(key=depth)
    return groups


# --- the stand-ins ------------------------------------------------------------------------------------------------


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def hivt_checkpoint(folder: Path) -> None:
    """An official-named HiVT-64 checkpoint (Lightning layout): the golden file's official weights."""
    import torch

    golden = torch.load(GOLDEN_HIVT, weights_only=True, map_location="cpu")
    torch.save({"state_dict": golden["state_dict"]}, folder / "HiVT-64.ckpt")


class LocalS3:
    """moto's S3 server on a free port, with the buckets a page's blocks name."""

    def __init__(self, buckets: set[str]):
        from moto.server import ThreadedMotoServer

        self.port = free_port()
        self.server = ThreadedMotoServer(ip_address="127.0.0.1", port=self.port, verbose=False)
        self.server.start()
        self.env = {"AWS_ENDPOINT_URL": f"http://127.0.0.1:{self.port}", "AWS_ACCESS_KEY_ID": "testing",
                    "AWS_SECRET_ACCESS_KEY": "testing", "AWS_DEFAULT_REGION": "us-east-1"}
        import boto3

        client = boto3.client("s3", endpoint_url=self.env["AWS_ENDPOINT_URL"], aws_access_key_id="testing",
                              aws_secret_access_key="testing", region_name="us-east-1")
        for bucket in sorted(buckets):
            client.create_bucket(Bucket=bucket)

    def stop(self) -> None:
        self.server.stop()


# --- running a group ----------------------------------------------------------------------------------------------


@dataclass
class GroupResult:
    name: str
    ok: bool
    seconds: float
    log: str
    skipped: str | None = None


def group_spec(group: list[Page], port: int) -> list[dict]:
    spec = []
    for page in group:
        for block in page.blocks:
            if block.kind in ("include", "data", "ci"):  # shown, not run here (a titled block is a "file")
                continue
            body = block.body.replace("localhost:8000", f"localhost:{port}").replace("--port 8000", f"--port {port}")
            spec.append({"page": block.page, "line": block.line, "kind": block.kind, "body": body,
                         "title": block.title})
    return spec


def run_group(name: str, group: list[Page], root: Path) -> GroupResult:
    folder = root / re.sub(r"[^A-Za-z0-9]+", "-", name)
    folder.mkdir(parents=True)
    stand_ins = {s for page in group for s in page.stand_ins}
    env = {**os.environ, "PATH": f"{BIN}{os.pathsep}{os.environ.get('PATH', '')}", "MPLBACKEND": "Agg",
           "SP_PROGRESS": "off", "COLUMNS": "120", "PYTHONUNBUFFERED": "1",
           "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}  # WORKERS groups share the cores: one thread each
    env.pop("VIRTUAL_ENV", None)
    s3 = None
    t0 = time.time()
    try:
        if "HiVT-64.ckpt" in stand_ins:
            if not GOLDEN_HIVT.is_file():
                return GroupResult(name, True, 0.0, "", skipped=f"{GOLDEN_HIVT} is absent (the official-named "
                                                                  "HiVT-64 weights the page imports)")
            hivt_checkpoint(folder)
        for stand_in in sorted(stand_ins - {"HiVT-64.ckpt", "s3"}):  # a file or folder of this repository
            source = REPO / stand_in
            if not source.exists():
                raise AssertionError(f"stand-in {stand_in}: neither a known stand-in nor a path of the repository")
            if source.is_dir():
                shutil.copytree(source, folder / stand_in, ignore=shutil.ignore_patterns("__pycache__", "*.egg-info"))
            else:
                (folder / stand_in).parent.mkdir(parents=True, exist_ok=True)
                shutil.copy(source, folder / stand_in)
        if "s3" in stand_ins:
            text = "".join(block.body for page in group for block in page.blocks)
            s3 = LocalS3(set(re.findall(r"s3://([a-z0-9][a-z0-9.-]+)/", text)))
            env.update(s3.env)
        spec = folder / ".docs-test-spec.json"
        spec.write_text(json.dumps(group_spec(group, free_port())))
        log_path = folder / ".docs-test.log"
        with log_path.open("w") as log:
            runner = subprocess.Popen([sys.executable, __file__, "--run", str(spec)], cwd=folder, env=env,
                                      stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                      start_new_session=True)
            try:
                code = runner.wait(timeout=PAGE_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                code = None
            finally:
                try:  # the runner's session: every process its blocks started (a background server included)
                    os.killpg(runner.pid, signal.SIGTERM)
                except ProcessLookupError:
                    pass
        log_text = log_path.read_text(errors="replace")
        if code is None:
            log_text += f"\n[docs test: timed out after {PAGE_TIMEOUT_S} s]"
        return GroupResult(name, code == 0, round(time.time() - t0, 1), log_text)
    finally:
        if s3 is not None:
            s3.stop()


def run_blocks(spec_path: str) -> int:
    """The runner (a fresh process, in the page's folder): every block in order; the first failure ends it."""
    spec = json.loads(Path(spec_path).read_text())
    namespaces: dict[str, dict] = {}
    for block in spec:
        where = f"{block['page']}:{block['line']}"
        print(f"\n::: {where} ({block['kind']})", flush=True)
        t0 = time.time()
        if block["kind"] == "file":
            Path(block["title"]).parent.mkdir(parents=True, exist_ok=True)
            Path(block["title"]).write_text(block["body"])
        elif block["kind"] == "bash":
            done = subprocess.run(["bash", "-e", "-c", block["body"]], stdin=subprocess.DEVNULL)
            if done.returncode != 0:
                print(f"::: FAILED {where}: bash exited {done.returncode}", flush=True)
                return 1
        else:
            namespace = namespaces.setdefault(block["page"], {"__name__": "__main__"})
            try:
                exec(compile(block["body"], where, "exec"), namespace)
            except BaseException:
                import traceback

                traceback.print_exc()
                print(f"::: FAILED {where}: the python block raised", flush=True)
                return 1
        print(f"::: {where} took {time.time() - t0:.1f} s", flush=True)
    return 0


# --- the tests ----------------------------------------------------------------------------------------------------


GROUPS = page_groups()


@pytest.fixture(scope="session")
def docs_runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, concurrent.futures.Future]:
    """Every page group started at once on WORKERS threads; each test waits for its own."""
    root = tmp_path_factory.mktemp("docs-commands")
    pool = concurrent.futures.ThreadPoolExecutor(max_workers=WORKERS)
    order = sorted(GROUPS, key=lambda n: -sum(len(p.blocks) for p in GROUPS[n]))  # the long groups first
    futures = {name: pool.submit(run_group, name, GROUPS[name], root) for name in order}
    yield futures
    pool.shutdown(wait=True, cancel_futures=True)


@pytest.mark.parametrize("group", sorted(GROUPS))
def test_page_commands_run(group: str, docs_runs: dict[str, concurrent.futures.Future]) -> None:
    result = docs_runs[group].result()
    if result.skipped:
        pytest.skip(result.skipped)
    print(f"{group}: {result.seconds} s")
    if not result.ok:
        pytest.fail(f"a documented command failed in {group} (pages: "
                    f"{', '.join(p.name for p in GROUPS[group])}):\n{result.log[-6000:]}", pytrace=False)


def test_fences_follow_the_rules() -> None:
    problems = []
    for path in pages():
        page = parse(path)
        for block in page.blocks:
            where = f"{block.page}:{block.line}"
            if block.lang not in RUN_LANGS | DATA_LANGS:
                problems.append(f"{where}: fence language {block.lang!r}: use bash/python (run by this test), a "
                                f"titled file block or a data language ({', '.join(sorted(DATA_LANGS))})")
            for include in block.includes:
                if not (REPO / include.split(":")[0]).is_file():
                    problems.append(f"{where}: includes {include}, which does not exist")
            for target in block.make_targets():
                if not re.search(rf"^make {target}\b", CI_RUN.read_text(), re.M):
                    problems.append(f"{where}: `make {target}` is run neither here nor by .ci/run")
            if block.kind == "data" and not block.title:
                problems += [f"{where}: a command in a data block (not run): {line.strip()}"
                             for line in block.body.splitlines() if COMMAND_LINE.match(line)]
        if path.name == "README.md" and any(b.includes or b.title for b in page.blocks):
            problems.append("README.md: GitHub shows neither snippet includes nor titles; use plain blocks")
    assert not problems, "\n".join(problems)


# Options of tools that are not this project's, as the pages use them.
OTHER_TOOLS = {
    "torchrun": {"--standalone", "--nproc-per-node", "--nnodes", "--rdzv-backend", "--rdzv-endpoint", "--rdzv-id"},
    "pip": {"--no-deps", "--target", "--no-build-isolation", "--quiet"},
    "sbatch": {"--array", "--nodes", "--gpus-per-node", "--dependency", "--wrap"},
    "mkdocs": {"--strict"},
    "tensorboard": {"--logdir"},
    "kubectl": {"--for", "--timeout"},
}
INLINE_CODE = re.compile(r"(?<!`)`([^`\n]+)`(?!`)")
FLAG = re.compile(r"(?<![\w-])(--[a-z][a-z0-9-]*)")
BENCH_COMMAND = re.compile(r"(?:\.venv/bin/)?python (bench/[\w/]+\.py)([^`]*)")


def cli_options() -> set[str]:
    """Every option (and --no- form) of every sp-* command and sub-command, from the click trees themselves."""
    import click
    import typer
    from smartpretrain.convert.cli import app as convert_app
    from smartpretrain.schema.cli import app as shards_app
    from smartpretrain.train.cli import app as train_app

    options: set[str] = set()
    def walk(command: click.Command) -> None:
        for param in command.params:
            options.update(o for o in (*param.opts, *param.secondary_opts) if o.startswith("--"))
        for sub in getattr(command, "commands", {}).values():
            walk(sub)
    for app in (convert_app, shards_app, train_app):
        walk(typer.main.get_command(app))
    return options


def prose(path: Path) -> str:
    """The page without its fenced blocks (those are run, or checked above)."""
    return FENCE.sub("", path.read_text())


def test_flags_in_prose_exist() -> None:
    known = cli_options() | set().union(*OTHER_TOOLS.values()) | {"--help", "--version"}
    bench_flags = {script: set(re.findall(r"add_argument\(\s*\"(--[a-z0-9-]+)\"", script.read_text()))
                   for script in (REPO / "bench").glob("*.py")}
    known |= set().union(*bench_flags.values())
    problems = []
    for path in pages():
        for code in INLINE_CODE.findall(prose(path)):
            for flag in FLAG.findall(code):
                if flag not in known:
                    problems.append(f"{path.relative_to(REPO)}: `{code}` names {flag}, which no command has")
    assert not problems, "\n".join(problems)


def test_bench_commands_in_prose_exist() -> None:
    problems, seen = [], 0
    for path in pages():
        for code in INLINE_CODE.findall(prose(path)):
            for script, rest in BENCH_COMMAND.findall(code):
                seen += 1
                file = REPO / script
                if not file.is_file():
                    problems.append(f"{path.relative_to(REPO)}: `{code}`: {script} does not exist")
                    continue
                declared = set(re.findall(r"add_argument\(\s*\"(--[a-z0-9-]+)\"", file.read_text()))
                declared |= {"--help", "--json"} if "bench_parser" in file.read_text() else {"--help"}
                problems += [f"{path.relative_to(REPO)}: `{code}`: {script} has no option {flag}"
                             for flag in FLAG.findall(rest) if flag not in declared]
    assert seen, "the figures page names no benchmark command"
    assert not problems, "\n".join(problems)


def test_snippet_includes_resolve_in_mkdocs_config() -> None:
    """The spec pages include schema/*.md from the repository root, which mkdocs.yml gives pymdownx.snippets."""
    config = (REPO / "mkdocs.yml").read_text()
    assert "base_path: [!relative $config_dir]" in config and "check_paths: true" in config
    for name in ("format.md", "serving.md"):
        includes = [inc for block in parse(DOCS / name).blocks for inc in block.includes]
        text = (DOCS / name).read_text()
        assert includes or re.search(r'^--8<-- "schema/\w+\.md"$', text, re.M), f"{name} includes no spec"


if __name__ == "__main__":  # the runner: python tests/test_docs_commands.py --run SPEC
    if len(sys.argv) == 3 and sys.argv[1] == "--run":
        raise SystemExit(run_blocks(sys.argv[2]))
    raise SystemExit("usage: test_docs_commands.py --run SPEC.json")
