"""Fixtures for the generated-client tests: a live Stride server (uvicorn on a free loopback port,
SQLite in a temporary folder) and clients generated from the document it serves, once per session.

A generator run fails the session's client tests on any line of output other than its
"Generating ..." line: warnings mean operations or schemas were left out."""

from __future__ import annotations

import importlib
import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from types import ModuleType

import pytest

from sim.harness.server import ServerProcess

PACKAGE = "stride_client"


def _tool(name: str) -> str:
    return str(Path(sys.executable).with_name(name))


def _tool_env() -> dict[str, str]:
    # The generator runs ruff on its output: the virtualenv's own, found on PATH.
    return {**os.environ, "PATH": str(Path(sys.executable).parent) + os.pathsep + os.environ.get("PATH", "")}


def assert_quiet(result: subprocess.CompletedProcess[str], tool: str) -> None:
    output = (result.stdout + result.stderr).strip().splitlines()
    noise = [line for line in output if line.strip() and not line.startswith("Generating ")]
    assert result.returncode == 0 and not noise, f"{tool} exited {result.returncode}:\n" + "\n".join(output)


def _import_from(folder: Path, name: str) -> ModuleType:
    sys.path.insert(0, str(folder))
    try:
        return importlib.import_module(name)
    finally:
        sys.path.remove(str(folder))


def _forget(name: str) -> None:
    for module in [m for m in sys.modules if m == name or m.startswith(name + ".")]:
        del sys.modules[module]


@pytest.fixture(scope="session")
def stride_server() -> Iterator[ServerProcess]:
    with ServerProcess() as server:
        yield server


@pytest.fixture(scope="session")
def stride_client(stride_server: ServerProcess, tmp_path_factory: pytest.TempPathFactory) -> Iterator[ModuleType]:
    """The package openapi-python-client generates from the live server's /openapi.json."""
    out = tmp_path_factory.mktemp("generated")
    config = out / "config.yaml"
    config.write_text(f"package_name_override: {PACKAGE}\n")
    result = subprocess.run(
        [_tool("openapi-python-client"), "generate", "--url", f"{stride_server.url}/openapi.json",
         "--output-path", str(out / PACKAGE), "--meta", "none", "--config", str(config)],
        capture_output=True, text=True, timeout=300, env=_tool_env(), check=False,
    )
    assert_quiet(result, "openapi-python-client")
    _forget(PACKAGE)
    package = _import_from(out, PACKAGE)
    # Its models and api subpackages loaded now, so that no test depends on another having
    # imported them first (``stride_client.models`` is not an attribute until it is imported).
    _import_from(out, f"{PACKAGE}.models")
    _import_from(out, f"{PACKAGE}.api")
    yield package
    _forget(PACKAGE)


@pytest.fixture(scope="session")
def document_models(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ModuleType]:
    """Pydantic models datamodel-code-generator generates from docs/openapi.json (strict mode,
    Python warnings as errors)."""
    out = tmp_path_factory.mktemp("datamodels")
    document = Path(__file__).resolve().parents[2] / "docs" / "openapi.json"
    result = subprocess.run(
        [sys.executable, "-W", "error", "-m", "datamodel_code_generator", "--input", str(document),
         "--input-file-type", "openapi", "--output-model-type", "pydantic_v2.BaseModel",
         "--target-python-version", "3.11", "--formatters", "builtin", "--schema-version-mode", "strict",
         "--strict-refs", "--use-annotated", "--field-constraints", "--output", str(out / "stride_models.py")],
        capture_output=True, text=True, timeout=300, env=_tool_env(), check=False,
    )
    assert_quiet(result, "datamodel-code-generator")
    _forget("stride_models")
    yield _import_from(out, "stride_models")
    _forget("stride_models")
