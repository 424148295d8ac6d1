"""The README's shell blocks against the code: the two set-up commands, every `qshape` invocation
(it must be `.venv/bin/qshape` and parse), the distributed example beside the embedded one, the
HTTP paths and query parameters, and the test suite's environment variables.

Blocks fenced as ```text are synopses and ```python is the library example; every other block is
meant to be pasted into a shell in the checkout, in order.
"""

from __future__ import annotations

import json
import re
import shlex
from urllib.parse import parse_qsl, urlsplit

import pytest

from service.cli import build_parser
from service_helpers import REPO

README = (REPO / "README.md").read_text()
BLOCKS = re.findall(r"^```(\w*)\n(.*?)^```", README, re.M | re.S)
SHELL = [body for lang, body in BLOCKS if lang not in ("text", "python")]


def section(title: str) -> str:
    start = README.index(f"\n## {title}\n")
    end = README.find("\n## ", start + 1)
    return README[start:end if end > 0 else None]


def shell_lines():
    """Each command line of the shell blocks, comments dropped and continuations joined."""
    for body in SHELL:
        for line in body.replace("\\\n", " ").splitlines():
            line = re.sub(r"(^|\s)#.*$", "", line).strip()
            if line:
                yield line


def qshape_invocations():
    """The argument lists of every `.venv/bin/qshape` call, `$(...)` and `$VAR` replaced by a word."""
    for line in shell_lines():
        pending = [line]
        while pending:
            text = pending.pop()
            while (inner := re.search(r"\$\(([^()]*)\)", text)) is not None:
                pending.append(inner.group(1))
                text = text[:inner.start()] + "job_x" + text[inner.end():]
            text = re.sub(r"\$\w+|\$\{\w+\}", "x", text)
            for xargs, call in re.findall(r"(\bxargs\b[^|;&]*)?\.venv/bin/qshape((?:\s+[^|;&)\s]+)*)", text):
                yield shlex.split(call) + (["job_x"] if xargs else [])


def test_fresh_machine_has_exactly_two_setup_commands():
    blocks = re.findall(r"^```\n(.*?)^```", section("Set up on a fresh machine"), re.M | re.S)
    assert len(blocks) == 2 and all(len(b.strip().splitlines()) == 1 for b in blocks)
    serve, tests = (b.strip() for b in blocks)
    for command in (serve, tests):
        assert command.startswith("python3 -m venv .venv && .venv/bin/pip install -q -e ")
    args = build_parser().parse_args(shlex.split(serve.rsplit("&&", 1)[1])[1:])
    assert args.command == "serve"  # embedded: no broker or database URL in the command
    assert "QSHAPE_" not in serve
    assert tests.endswith("&& .venv/bin/python -m pytest -q")


def test_shell_blocks_call_the_venvs_qshape():
    bare = [line for line in shell_lines() if re.search(r"(^|[;|&(]|\bxargs( -\w+)*)\s*qshape\s", line)]
    assert not bare, f"`qshape` is .venv/bin/qshape on a fresh machine: {bare}"


def test_every_qshape_invocation_parses():
    parser = build_parser()
    calls = list(qshape_invocations())
    assert len(calls) > 20
    commands = set()
    for argv in calls:
        try:
            args = parser.parse_args(argv)
        except SystemExit:
            pytest.fail(f"`.venv/bin/qshape {shlex.join(argv)}` does not parse")
        commands.add(args.command)
    # the listing, cancel and delete commands are shown in use
    assert {"serve", "worker", "keys", "upload", "submit", "status", "download", "encode", "decode",
            "datasets", "jobs", "cancel", "delete", "decompose"} <= commands, commands


def test_no_placeholder_ids_in_shell_blocks():
    for line in shell_lines():
        assert not re.search(r"\b(ds|job)_\.\.\.|\bKEY_ID\b(?!=)|qsk_\.\.\.", line.replace("$KEY_ID", "")), line


def test_background_servers_are_stopped():
    for body in SHELL:
        for var in re.findall(r"&\s*(\w+)=\$!", body):
            assert re.search(rf"^kill\b[^\n]*\${var}\b", body, re.M), f"{var} is started but never killed"


def test_distributed_example_beside_the_embedded_one():
    setup = re.findall(r"^```\n(.*?)^```", section("Set up on a fresh machine"), re.M | re.S)[0]
    embedded = build_parser().parse_args(shlex.split(setup.rsplit("&&", 1)[1])[1:])
    block = next(b for b in SHELL if "QSHAPE_BROKER_URL=" in b)
    env = dict(re.findall(r"(QSHAPE_\w+)=(\S+)", block))
    database = urlsplit(env["QSHAPE_DATABASE_URL"]).path.lstrip("/")
    assert re.search(rf"^createdb\b.*\b{database}\b", block, re.M), "the example creates the database it uses"
    assert env["QSHAPE_DATA_DIR"] != embedded.data_dir
    serve = next(argv for argv in qshape_invocations() if argv[:1] == ["serve"] and "--data-dir" not in argv)
    assert build_parser().parse_args(serve).port not in (None, embedded.port)
    assert "worker" in block and re.search(r"\bunset\b[^\n]*QSHAPE_BROKER_URL", block)


def test_http_paths_and_query_parameters_exist():
    doc = json.loads((REPO / "api-schema" / "openapi.json").read_text())
    patterns = {re.sub(r"\\\{\w+\\\}", r"[^/]+", re.escape(p)): p for p in doc["paths"]}
    urls = re.findall(r"localhost:8000(/[^\s'\"]*)", "\n".join(shell_lines()))
    assert len(urls) > 8
    for url in urls:
        parts = urlsplit(url.replace("$", ""))
        matched = [p for rx, p in patterns.items() if re.fullmatch(rx, parts.path)]
        assert matched, url
        declared = {q["name"] for p in matched for op in doc["paths"][p].values() for q in op.get("parameters", [])
                    if q["in"] == "query"}
        assert {k for k, _ in parse_qsl(parts.query)} <= declared, url


def test_the_tests_environment_variables_are_documented():
    text = "\n".join(p.read_text() for p in sorted((REPO / "tests").glob("*.py")))
    found = dict(re.findall(r'os\.environ\.get\("([A-Z_]+)"(?:, "([^"]*)")?', text))
    assert {"CI", "CHROMIUM", "QSHAPE_TEST_REDIS_URL", "QSHAPE_TEST_POSTGRES_URL", "QSHAPE_DATASETS"} <= set(found)
    for name, default in found.items():
        assert f"`{name}`" in README, name
        if default:
            assert f"`{default}`" in README, (name, default)
    assert "CI=true" in README and re.search(r"about \d+.\d+ minutes", section("Set up on a fresh machine"))
