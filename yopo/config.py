"""Load, validate and specialise ``params.yaml``.

One loader and one source of defaults: the JSON Schema in
``workflow/schemas/params.schema.yaml`` is used here and by the Snakefile
(``snakemake.utils.validate``). Errors name the offending key path and what is
allowed, e.g. ``params.yaml: train.lr: -1 is less than or equal to the minimum of 0``.
"""

from __future__ import annotations

import copy
import difflib
from pathlib import Path
from typing import Any, Iterable, Mapping

import yaml

from .io import ConfigError

REPO_ROOT = Path(__file__).resolve().parent.parent
SCHEMA_PATH = REPO_ROOT / "workflow" / "schemas" / "params.schema.yaml"
DEFAULT_PARAMS = REPO_ROOT / "params.yaml"


def load_schema(path: str | Path = SCHEMA_PATH) -> dict:
    """The params JSON Schema as a dict."""
    with open(path, encoding="utf-8") as fh:
        return yaml.safe_load(fh)


def _key_path(error: Any) -> str:
    return ".".join(str(p) for p in error.absolute_path) or "<top level>"


def _format_error(error: Any, source: str) -> str:
    where = _key_path(error)
    if error.validator == "additionalProperties":
        allowed = sorted(error.schema.get("properties", {}))
        unexpected = sorted(set(error.instance) - set(allowed))
        parts = []
        for key in unexpected:
            full = key if where == "<top level>" else f"{where}.{key}"
            close = difflib.get_close_matches(key, allowed, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            parts.append(f"{source}: {full}: unknown key{hint}; allowed keys: {', '.join(allowed)}")
        return "\n".join(parts)
    if error.validator == "enum":
        return f"{source}: {where}: {error.instance!r} is not allowed; allowed values: {', '.join(map(repr, error.validator_value))}"
    if error.validator == "required":
        return f"{source}: {where}: {error.message}"
    return f"{source}: {where}: {error.message}"


def _fill_defaults(schema: Mapping[str, Any], instance: Any, root: Mapping[str, Any]) -> None:
    """Insert schema ``default`` values for missing object properties (recursively)."""
    if "$ref" in schema:
        ref = schema["$ref"]
        node: Any = root
        for part in ref.lstrip("#/").split("/"):
            node = node[part]
        merged = dict(node)
        merged.update({k: v for k, v in schema.items() if k != "$ref"})
        schema = merged
    if not isinstance(instance, dict) or schema.get("type") != "object":
        return
    for key, sub in schema.get("properties", {}).items():
        if key not in instance:
            if "default" in sub:
                instance[key] = copy.deepcopy(sub["default"])
            elif sub.get("type") == "object" and sub.get("properties"):
                instance[key] = {}
        if key in instance:
            _fill_defaults(sub, instance[key], root)


def validate_params(params: dict, source: str = "params.yaml", schema: dict | None = None) -> dict:
    """Validate ``params`` in place against the schema (defaults filled in) and return it.

    Raises :class:`ConfigError` listing every violation with its key path.
    """
    import jsonschema

    schema = schema or load_schema()
    if not isinstance(params, dict):
        raise ConfigError(f"{source}: the top level must be a mapping, got {type(params).__name__}")
    _fill_defaults(schema, params, schema)
    validator = jsonschema.Draft202012Validator(schema)
    errors = sorted(validator.iter_errors(params), key=lambda e: list(map(str, e.absolute_path)))
    if errors:
        raise ConfigError("\n".join(_format_error(e, source) for e in errors))
    return params


# Params that change how often a run logs, checkpoints and evaluates, where it runs (world size:
# the global batch is checked separately), how it loads its images (workers, cache) or how its
# data files are made (that reaches a run through its index), not what it computes: a run may
# resume under other values, and the workflow does not re-train when they change.
RESUME_FREE_PARAMS = (
    "train.log_every_steps", "train.checkpoint_every_steps", "train.keep_checkpoint_steps", "train.optimizer_impl",
    "train.eval_every_epochs", "train.eval_every_steps", "train.eval_max_images", "train.dvclive",
    "data.loader.num_workers", "data.loader.cache_gb", "data.prepare", "data.synthetic", "distributed", "evaluation", "workflow", "paths",
    "variants",
)


def without_keys(tree: Mapping[str, Any], dotted: Iterable[str]) -> dict:
    """A copy of ``tree`` without the entries at the ``dotted`` key paths (``"train.dvclive"``
    drops one key, ``"distributed"`` a whole section); paths that are absent are ignored."""
    out = copy.deepcopy(dict(tree))
    for path in dotted:
        *parents, last = path.split(".")
        node: Any = out
        for key in parents:
            node = node.get(key) if isinstance(node, dict) else None
        if isinstance(node, dict):
            node.pop(last, None)
    return out


def deep_merge(base: Mapping[str, Any], overrides: Mapping[str, Any]) -> dict:
    """A copy of ``base`` with ``overrides`` merged in recursively (mappings merge, other values replace)."""
    out = copy.deepcopy(dict(base))
    for key, value in overrides.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = deep_merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def _set_dotted(params: dict, dotted: str, value: Any, source: str) -> None:
    keys = dotted.split(".")
    node = params
    for k in keys[:-1]:
        if not isinstance(node.get(k), dict):
            raise ConfigError(f"{source}: {dotted}: {k!r} is not a section")
        node = node[k]
    node[keys[-1]] = value


def parse_override(text: str) -> tuple[str, Any]:
    """Parse ``key.path=value`` (value read as YAML, so ``1e-4``, ``true`` and ``[a, b]`` work)."""
    if "=" not in text:
        raise ConfigError(f"override {text!r}: expected KEY.PATH=VALUE")
    key, raw = text.split("=", 1)
    value = yaml.safe_load(raw)
    if isinstance(value, str):
        # YAML 1.1 reads "2e-4" (no dot) as a string; users mean a number.
        try:
            value = float(value)
        except ValueError:
            pass
    return key.strip(), value


def variant_names(params: Mapping[str, Any]) -> list[str]:
    """Names of the named variants declared in ``params['variants']``."""
    return sorted(params.get("variants", {}))


def apply_variant(params: dict, variant: str | None, source: str = "params.yaml") -> dict:
    """Return ``params`` with the named variant's overrides merged in (``None``/"base" = unchanged).

    Several variants may be combined with ``+`` (``tiny+t3_r50_baseline``): applied left to right.
    """
    if variant in (None, "", "base"):
        return params
    out = params
    for name in variant.split("+"):
        variants = params.get("variants", {})
        if name not in variants:
            close = difflib.get_close_matches(name, list(variants), n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise ConfigError(
                f"{source}: unknown variant {name!r}{hint}; valid variants: {', '.join(sorted(variants)) or '(none)'}"
            )
        out = deep_merge(out, variants[name]["overrides"])
    return out


def load_params(
    path: str | Path | None = None,
    variant: str | None = None,
    overrides: Iterable[str] | Mapping[str, Any] | None = None,
    validate_variants: bool = True,
) -> dict:
    """Load, validate and specialise a params file.

    Args:
        path: the YAML file (default: the repository's ``params.yaml``).
        variant: a name (or ``a+b``) from ``variants:`` whose overrides are applied.
        overrides: ``KEY.PATH=VALUE`` strings or a ``{dotted key: value}`` mapping applied last.
        validate_variants: also check that every declared variant yields valid params,
            so a misspelt key inside a variant fails at once.

    Returns:
        The validated dict with defaults filled in; ``params['_variant']`` records the variant.
    """
    path = Path(path) if path is not None else DEFAULT_PARAMS
    source = str(path)
    try:
        with open(path, encoding="utf-8") as fh:
            raw = yaml.safe_load(fh)
    except FileNotFoundError:
        raise ConfigError(f"{source}: params file not found") from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"{source}: not valid YAML ({exc})") from None
    schema = load_schema()
    params = validate_params(raw if raw is not None else {}, source, schema)
    if validate_variants:
        for name in variant_names(params):
            validate_params(apply_variant(params, name, source), f"{source} (variant {name})", schema)
    params = apply_variant(params, variant, source)
    if overrides:
        items = overrides.items() if isinstance(overrides, Mapping) else map(parse_override, overrides)
        params = copy.deepcopy(params)
        for key, value in items:
            if key == "variants" or key.startswith("variants."):
                # the variant is already applied: an edit of its definition would be ignored
                raise ConfigError(f"{source}: override {key!r}: overrides apply after the variant, so they cannot "
                                  "edit a variant's definition; override the key itself (e.g. train.lr=...) "
                                  "or edit params.yaml")
            _set_dotted(params, key, value, source)
    params = validate_params(params, f"{source}" + (f" (variant {variant})" if variant else ""), schema)
    params["_variant"] = variant or "base"
    return params
