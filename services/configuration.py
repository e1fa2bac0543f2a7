"""Every setting the environment can set: the settings models of all services, found, listed and checked.

The models are found, not listed: every module under ``shared/`` and ``services/`` whose source
defines a ``BaseSettings`` subclass is imported, and every subclass with a ``GSM_`` prefix counts. A new
settings model therefore shows up in ``docs/configuration.md`` (generated, checked for drift by
``gsm schemas --check``) and in the start-up check of unknown variables without being registered.

* :func:`settings_models` - the models, sorted by prefix;
* :func:`env_variables` - ``{GSM_NAME: (model, dotted field path, FieldInfo)}`` for every leaf;
* :func:`unknown_variables` - the ``GSM_*`` names in an environment that no model declares;
* :func:`check_environment` - raises :class:`UnknownSettingError` naming them (every ``gsm`` command);
* :func:`env_name` / :func:`settings_env` - variable names and values built from a model's fields (a
  renamed field fails where its variable is written);
* :func:`markdown` - the text of ``docs/configuration.md``.
"""

from __future__ import annotations

import importlib
import os
from collections.abc import Mapping
from pathlib import Path

from pydantic import BaseModel
from pydantic.fields import FieldInfo
from pydantic_core import PydanticUndefined
from pydantic_settings import BaseSettings

REPO = Path(__file__).resolve().parent.parent
PACKAGES = ("shared", "services")
#: Variables the processes read that no settings model owns (the test suite's own knobs).
RESERVED_PREFIXES = ("GSM_TEST_",)
#: Variables of the host's shell that compose.yaml and the image's build read, never a process (the bus
#: credentials folder, the host network's router port, scripts/docker_offline.sh's inputs).
HOST_ONLY = ("GSM_BUS_CREDENTIALS", "GSM_ROUTER_PORT", "GSM_BASE_IMAGE", "GSM_WHEELHOUSE", "GSM_WHEELHOUSE_STORE")
#: Variables that were renamed or removed: the start-up check says what took their place.
RETIRED = {
    "GSM_MAPPING_MAPS_DIR": "renamed: GSM_MAPS_DIR",
    "GSM_LIFTING_MAPS_DIR": "renamed: GSM_MAPS_DIR",
    "GSM_PLANNING_MAPS_DIR": "renamed: GSM_MAPS_DIR",
    "GSM_LOCALIZATION_MAPS_ROOT": "renamed: GSM_MAPS_DIR",
    "GSM_GATEWAY_QUERY_TIMEOUT_S": "renamed: GSM_GATEWAY_INFO_TIMEOUT_S",
    "GSM_PLANNING_DRIVE_ON_PLAN": "removed: a plan never drives; send robot/{robot_id}/navigate "
                                  "(POST /v1/robots/{robot_id}/navigate)",
}


class UnknownSettingError(ValueError):
    """A ``GSM_*`` environment variable that no settings model declares (a typo would be ignored)."""


def _import_settings_modules() -> None:
    for pkg in PACKAGES:
        for path in sorted((REPO / pkg).rglob("*.py")):
            if "BaseSettings" not in path.read_text(encoding="utf-8", errors="ignore"):
                continue
            mod = ".".join(path.relative_to(REPO).with_suffix("").parts)
            if mod.endswith("__init__") or mod == __name__:
                continue
            importlib.import_module(mod)


def _subclasses(cls: type) -> list[type]:
    out = []
    for sub in cls.__subclasses__():
        out.append(sub)
        out.extend(_subclasses(sub))
    return out


def settings_models() -> list[type[BaseSettings]]:
    """Every ``BaseSettings`` model of this project with a ``GSM_`` prefix, sorted by prefix."""
    _import_settings_modules()
    found = {c for c in _subclasses(BaseSettings)
             if c.__module__.split(".")[0] in PACKAGES and str(c.model_config.get("env_prefix", "")).startswith("GSM_")}
    return sorted(found, key=lambda c: (c.model_config["env_prefix"], c.__name__))


def section_model(info: FieldInfo) -> type[BaseModel] | None:
    t = info.annotation
    return t if isinstance(t, type) and issubclass(t, BaseModel) else None


def _leaves(model: type[BaseModel], prefix: str, delim: str | None, path: str):
    for name, info in model.model_fields.items():
        env = prefix + name.upper()
        sub = section_model(info) if delim else None
        if sub is not None:
            yield env, f"{path}{name}", info, True  # the whole section as JSON
            yield from _leaves(sub, env + delim, delim, f"{path}{name}.")
        else:
            yield env, f"{path}{name}", info, False


def env_variables() -> dict[str, tuple[type[BaseSettings], str, FieldInfo]]:
    """``{GSM_NAME: (model, field path, field)}`` for every variable a model reads (sections included)."""
    out: dict[str, tuple[type[BaseSettings], str, FieldInfo]] = {}
    for model in settings_models():
        cfg = model.model_config
        for env, path, info, _ in _leaves(model, str(cfg["env_prefix"]).upper(), cfg.get("env_nested_delimiter"), ""):
            out.setdefault(env, (model, path, info))
    return out


def env_name(model: type[BaseSettings], path: str) -> str:
    """The environment variable of ``model``'s field ``path`` (dotted: ``"train.time_budget_s"``).

    Raises ``KeyError`` when the model has no such field, so that a renamed field fails loudly where
    its variable is written (the evaluation's service environments)."""
    cfg = model.model_config
    node: type[BaseModel] = model
    parts = path.split(".")
    for i, part in enumerate(parts):
        if part not in node.model_fields:
            raise KeyError(f"{model.__name__} has no field {'.'.join(parts[:i + 1])!r}")
        if i < len(parts) - 1:
            sub = section_model(node.model_fields[part])
            if sub is None or not cfg.get("env_nested_delimiter"):
                raise KeyError(f"{model.__name__}.{'.'.join(parts[:i + 1])} is not a section")
            node = sub
    return str(cfg["env_prefix"]).upper() + str(cfg.get("env_nested_delimiter") or "").join(p.upper() for p in parts)


def _env_value(v: object) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (list, tuple)):
        return ",".join(map(str, v))
    return "null" if v is None else str(v)


def settings_env(model: type[BaseSettings], values: Mapping[str, object]) -> dict[str, str]:
    """``{variable: text}`` that sets ``model``'s fields ``values`` (dotted paths: ``{"train.iterations": 5}``)
    in a child process's environment. Raises ``KeyError`` on a field the model lacks."""
    return {env_name(model, path): _env_value(v) for path, v in values.items()}


def unknown_variables(environ: Mapping[str, str] | None = None) -> list[str]:
    """The ``GSM_*`` names in ``environ`` (default: this process's) that no settings model declares."""
    env = os.environ if environ is None else environ
    known = env_variables()
    return sorted(k for k in env if k.upper().startswith("GSM_") and k.upper() not in known
                  and not k.upper().startswith(RESERVED_PREFIXES) and k.upper() not in HOST_ONLY)


def check_environment(environ: Mapping[str, str] | None = None) -> None:
    """Raise :class:`UnknownSettingError` naming every undeclared ``GSM_*`` variable (with a near match)."""
    bad = unknown_variables(environ)
    if not bad:
        return
    import difflib

    known = list(env_variables())
    parts = []
    for name in bad:
        if name.upper() in RETIRED:
            parts.append(f"{name} ({RETIRED[name.upper()]})")
            continue
        near = difflib.get_close_matches(name.upper(), known, n=1)
        parts.append(f"{name} (did you mean {near[0]}?)" if near else name)
    raise UnknownSettingError("unknown GSM_ environment variable(s): " + ", ".join(parts)
                              + "; docs/configuration.md lists every setting")


def _default(info: FieldInfo) -> str:
    if info.default_factory is not None:
        try:
            v = info.default_factory()
        except TypeError:
            return "(computed)"
        if isinstance(v, BaseModel):
            return "(section)"
    else:
        v = info.default
    if v is PydanticUndefined:
        return "(required)"
    if isinstance(v, Path) and str(v).startswith(str(Path.home())):
        return "(computed)"  # per-user default, e.g. ~/.local/share/gauscoremap
    if isinstance(v, (list, tuple)):
        return ",".join(map(str, v)) if len(str(v)) < 60 else f"{len(v)} items"
    if v is None:
        return "null"
    if hasattr(v, "value"):
        v = v.value
    return str(v).lower() if isinstance(v, bool) else str(v)


def _type(info: FieldInfo) -> str:
    t = info.annotation
    s = getattr(t, "__name__", None) if isinstance(t, type) else None
    s = s or str(t).replace("typing.", "").replace("pathlib.", "").replace("pydantic.types.", "")
    for drop in ("typing_extensions.", "Annotated[", ", NoDecode]"):
        s = s.replace(drop, "")
    return s.replace("|", "\\|")


def _cell(text: str | None) -> str:
    return (text or "").replace("|", "\\|").replace("\n", " ")


def markdown() -> str:
    """The text of ``docs/configuration.md``."""
    lines = [
        "# Configuration",
        "",
        "<!-- generated by `gsm schemas` from the settings models (services/configuration.py); "
        "`gsm schemas --check` fails on drift: do not edit by hand -->",
        "",
        "Every setting comes from the environment. Shared settings have the prefix `GSM_`; each service's "
        "have `GSM_<SERVICE>_`, with `__` between a section and its field (`GSM_MAPPING_OPTIM__MAX_SCALE_M`). "
        "A whole section can also be given as JSON (`GSM_PLANNING_CONTROLLER='{\"discrete\": true}'`). "
        "Lists are comma-separated or JSON; `null` sets an optional setting to none. A `GSM_` variable that "
        "no model below declares stops every `gsm` command at start with its name, so a typo cannot pass "
        "silently (`GSM_TEST_*` and the host's `GSM_BUS_CREDENTIALS` of compose.yaml excepted).",
        "",
    ]
    for model in settings_models():
        cfg = model.model_config
        prefix = str(cfg["env_prefix"])
        doc = (model.__doc__ or "").strip().splitlines()
        lines += [f"## `{prefix}*`: {model.__name__} (`{model.__module__}`)", ""]
        if doc and not doc[0].startswith(("Usage docs", "Base class")):
            lines += [doc[0], ""]
        lines += ["| variable | type | default | description |", "| --- | --- | --- | --- |"]
        for env, _, info, is_section in _leaves(model, prefix.upper(), cfg.get("env_nested_delimiter"), ""):
            if is_section:
                continue
            lines.append(f"| `{env}` | {_type(info)} | `{_cell(_default(info))}` | {_cell(info.description)} |")
        lines.append("")
    return "\n".join(lines)


def doc_files() -> dict[str, str]:
    """``{path relative to the repository: text}`` of the generated docs (``gsm schemas`` writes them)."""
    return {"docs/configuration.md": markdown()}
