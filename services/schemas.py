"""Generated, committed JSON Schemas of every bus message and of the key table (``api_schemas/``).

``gsm schemas`` writes them; ``gsm schemas --check`` fails (exit 1) when the committed files drift
from the code, and is part of the test suite. Other generators (the gateway's OpenAPI document) plug in
through :data:`EXTRA_GENERATORS`; generated documents elsewhere in the repository (``docs/configuration.md``,
from every settings model) through :data:`DOC_GENERATORS`, checked and written the same way.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import json
import sys
from pathlib import Path
from typing import Callable

from shared import keys
from shared.messages import REGISTRY

REPO = Path(__file__).resolve().parent.parent
ROOT = REPO / "api_schemas"
# module path -> function returning {relative file name: JSON object}; imported only if present.
EXTRA_GENERATORS: dict[str, str] = {"services.gateway.app": "schema_files"}
# module path -> function returning {path relative to the repository: text}; imported only if present.
DOC_GENERATORS: dict[str, str] = {"services.configuration": "doc_files"}


def _generator(module: str, fn: str) -> Callable[[], dict] | None:
    try:
        mod = importlib.import_module(module)
    except ModuleNotFoundError as exc:
        if exc.name and module.startswith(exc.name):
            return None
        raise
    return getattr(mod, fn)


def _dump(obj: object) -> str:
    return json.dumps(obj, indent=2, sort_keys=True) + "\n"


def generate() -> dict[str, str]:
    """Every schema file as ``{relative path: text}``."""
    files: dict[str, str] = {}
    for name in sorted(REGISTRY):
        cls = REGISTRY[name]
        schema = cls.model_json_schema()
        schema["$id"] = f"https://gauscoremap.dev/schemas/bus/{name}.v{cls.msg_version}.json"
        schema["x-gsm-type"] = name
        schema["x-gsm-version"] = cls.msg_version
        files[f"bus/{name}.v{cls.msg_version}.json"] = _dump(schema)
    files["keys.json"] = _dump(
        {"prefix": keys.PREFIX, "keys": {n: dataclasses.asdict(s) for n, s in sorted(keys.KEYS.items())}}
    )
    for module, fn in EXTRA_GENERATORS.items():
        gen = _generator(module, fn)
        if gen is not None:
            files.update({k: _dump(v) for k, v in gen().items()})
    return files


def generate_docs() -> dict[str, str]:
    """Every generated document outside ``api_schemas/`` as ``{path relative to the repository: text}``."""
    files: dict[str, str] = {}
    for module, fn in DOC_GENERATORS.items():
        gen = _generator(module, fn)
        if gen is not None:
            files.update(gen())
    return files


def check(root: Path = ROOT, repo: Path | None = REPO) -> list[str]:
    """Differences between the committed schemas under ``root`` (and, unless ``repo`` is None, the generated
    documents under ``repo``) and the code (empty = no drift)."""
    want = generate()
    have = {str(p.relative_to(root)): p.read_text() for p in root.rglob("*.json")} if root.exists() else {}
    problems = [f"missing: {k}" for k in sorted(want.keys() - have.keys())]
    problems += [f"stale (no longer generated): {k}" for k in sorted(have.keys() - want.keys())]
    problems += [f"differs: {k}" for k in sorted(want.keys() & have.keys()) if want[k] != have[k]]
    for rel, text in (generate_docs() if repo is not None else {}).items():
        p = repo / rel
        if not p.exists():
            problems.append(f"missing: {rel}")
        elif p.read_text() != text:
            problems.append(f"differs: {rel}")
    return problems


def write(root: Path = ROOT, repo: Path | None = REPO) -> int:
    files = generate()
    for rel, text in (generate_docs() if repo is not None else {}).items():
        (repo / rel).parent.mkdir(parents=True, exist_ok=True)
        (repo / rel).write_text(text)
    for old in root.rglob("*.json") if root.exists() else []:
        if str(old.relative_to(root)) not in files:
            old.unlink()
    for rel, text in files.items():
        p = root / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text)
    return len(files)


def main(args: argparse.Namespace) -> int:
    root = args.dir or ROOT
    repo = REPO if args.dir is None else None  # --dir: the schemas alone, elsewhere
    if args.check:
        problems = check(root, repo)
        for p in problems:
            print(p, file=sys.stderr)
        if problems:
            print("schemas drifted from the code: run `gsm schemas` and commit api_schemas/ and docs/configuration.md",
                  file=sys.stderr)
            return 1
        print(f"api_schemas/ matches the code ({len(generate())} files)")
        return 0
    print(f"wrote {write(root, repo)} schema files to {root}" + (" and the generated docs" if repo else ""))
    return 0
