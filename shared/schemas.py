"""Generated, committed JSON Schemas of every bus message and of the key table (``api_schemas/``).

``gsm schemas`` writes them; ``gsm schemas --check`` fails (exit 1) when the committed files drift
from the code, and is part of the test suite. Other generators (the gateway's OpenAPI document) plug in
through :data:`EXTRA_GENERATORS`.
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

ROOT = Path(__file__).resolve().parent.parent / "api_schemas"
# module path -> function returning {relative file name: JSON object}; imported only if present.
EXTRA_GENERATORS: dict[str, str] = {"services.gateway.app": "schema_files"}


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
        try:
            mod = importlib.import_module(module)
        except ModuleNotFoundError as exc:
            if exc.name and module.startswith(exc.name):
                continue
            raise
        gen: Callable[[], dict[str, object]] = getattr(mod, fn)
        files.update({k: _dump(v) for k, v in gen().items()})
    return files


def check(root: Path = ROOT) -> list[str]:
    """Differences between the committed schemas under ``root`` and the code (empty = no drift)."""
    want = generate()
    have = {str(p.relative_to(root)): p.read_text() for p in root.rglob("*.json")} if root.exists() else {}
    problems = [f"missing: {k}" for k in sorted(want.keys() - have.keys())]
    problems += [f"stale (no longer generated): {k}" for k in sorted(have.keys() - want.keys())]
    problems += [f"differs: {k}" for k in sorted(want.keys() & have.keys()) if want[k] != have[k]]
    return problems


def write(root: Path = ROOT) -> int:
    files = generate()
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
    if args.check:
        problems = check(root)
        for p in problems:
            print(p, file=sys.stderr)
        if problems:
            print("schemas drifted from the code: run `gsm schemas` and commit api_schemas/", file=sys.stderr)
            return 1
        print(f"api_schemas/ matches the code ({len(generate())} files)")
        return 0
    print(f"wrote {write(root)} schema files to {root}")
    return 0
