"""Load, validate and specialise ``params.yaml``.

One loader and one source of defaults: the JSON Schema in
``workflow/schemas/params.schema.yaml`` is used here and by the Snakefile
(``snakemake.utils.validate``). Errors name the offending key path and what is
allowed, e.g. ``params.yaml: train.lr: -1 is less than or equal to the minimum of 0``.

Stricter than plain JSON Schema, because every value ends up in Python code: an ``integer``
key takes a Python int only (not ``128.0``, which torch refuses much later with a raw
TypeError), a number must be finite (NaN passes every ``minimum``), and a key repeated in one
YAML mapping is an error (YAML keeps the last one silently). Files are read as YAML 1.1, as
the workflow reads them, so there ``2e-4`` (no dot) is text and the error says to write
``2.0e-4``; a ``--set`` value also takes such a number.
"""

from __future__ import annotations

import copy
import difflib
import functools
import math
import re
from pathlib import Path
from typing import Any, Iterable, Iterator, Mapping

import yaml

from .io import ConfigError, read_text

REPO_ROOT = Path(__file__).resolve().parent.parent
SCHEMA_PATH = REPO_ROOT / "workflow" / "schemas" / "params.schema.yaml"
DEFAULT_PARAMS = REPO_ROOT / "params.yaml"

# A number as YAML 1.2 and Python's float() spell it, some of which YAML 1.1 reads as text
# (``2e-4``, ``1.0e4``: no dot, or an unsigned exponent). Deliberately not ``nan`` or ``inf``.
_NUMBER_RE = re.compile(r"[-+]?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:[eE][-+]?[0-9]+)?")


# --------------------------------------------------------------------------- YAML


def _yaml_problem(exc: yaml.YAMLError) -> tuple[int | None, str]:
    """(1-based line or None, one-line description) of a PyYAML error, whose str() spans lines."""
    mark = getattr(exc, "problem_mark", None) or getattr(exc, "context_mark", None)
    parts = [getattr(exc, "context", None), getattr(exc, "problem", None) or getattr(exc, "reason", None)]
    text = "; ".join(str(p) for p in parts if p) or " ".join(str(exc).split())
    return (mark.line + 1 if mark is not None else None), text


def _refuse_duplicate_keys(root: yaml.Node, source: str, with_line: bool, root_path: str = "") -> None:
    """Raise :class:`ConfigError` for the first key given twice in one mapping: PyYAML keeps the
    last silently, so a pasted second ``train:`` block would replace the whole first one."""
    seen: set[int] = set()  # an alias reaches a node twice (aliases may even form a cycle)
    stack: list[tuple[yaml.Node, str]] = [(root, root_path)]
    while stack:
        node, where = stack.pop()
        if id(node) in seen:
            continue
        seen.add(id(node))
        if isinstance(node, yaml.MappingNode):
            first: dict[tuple[str, str], int] = {}
            for key_node, value_node in node.value:
                if not isinstance(key_node, yaml.ScalarNode):
                    continue
                path = f"{where}.{key_node.value}" if where else key_node.value
                line = key_node.start_mark.line + 1
                key = (key_node.tag, key_node.value)
                if key in first:
                    at = f"{source}:{line}" if with_line else source
                    also = f" (first on line {first[key]})" if with_line else ""
                    raise ConfigError(f"{at}: {path}: duplicate key {key_node.value!r}{also}; "
                                      "YAML would silently keep only the last one")
                first[key] = line
                stack.append((value_node, path))
        elif isinstance(node, yaml.SequenceNode):
            stack.extend((item, f"{where}.{i}" if where else str(i)) for i, item in enumerate(node.value))


def parse_yaml(text: str, source: str, *, with_line: bool = True, key_path: str = "") -> Any:
    """``yaml.safe_load(text)`` (YAML 1.1) that also refuses a key repeated in a mapping.

    Errors are one-line :class:`ConfigError` messages that start with ``source`` and, for a
    file (``with_line``), the line: ``params.yaml:97: train.lr: duplicate key 'lr' (first on line 90); ...``.
    ``key_path`` is where the text sits in the params (a ``--set`` value), for the messages.
    """
    loader = yaml.SafeLoader(text)
    try:
        node = loader.get_single_node()
        if node is None:
            return None
        _refuse_duplicate_keys(node, source, with_line, key_path)
        return loader.construct_document(node)
    except yaml.YAMLError as exc:
        line, problem = _yaml_problem(exc)
        where = f"{source}:{line}" if with_line and line is not None else source
        raise ConfigError(f"{where}: {key_path + ': ' if key_path else ''}not valid YAML ({problem})") from None
    finally:
        loader.dispose()


def load_yaml(path: str | Path, what: str = "params file") -> Any:
    """Read a YAML file with :func:`parse_yaml`; a missing, unreadable, non-UTF-8 or malformed
    file (or a folder) raises :class:`ConfigError` naming it."""
    source = str(path)
    text = read_text(path, what, ConfigError)
    return parse_yaml(text, source)


def load_schema(path: str | Path = SCHEMA_PATH) -> dict:
    """The params JSON Schema as a dict."""
    return load_yaml(path, "schema file")


# --------------------------------------------------------------------------- validation


def _key_path(error: Any) -> str:
    return ".".join(str(p) for p in error.absolute_path) or "<top level>"


def _yaml11_spelling(text: str, integer: bool) -> str:
    """How to write the number ``text`` so that YAML 1.1 reads a number: ``2e-4`` -> ``2.0e-4``."""
    value = float(text)
    if integer and value.is_integer():
        return str(int(value))
    mantissa, _, exponent = text.strip().lower().partition("e")
    if "." not in mantissa:
        mantissa += ".0"
    if exponent and exponent[0] not in "+-":
        exponent = "+" + exponent
    return mantissa + (f"e{exponent}" if exponent else "")


def _type_hint(error: Any) -> str:
    """Why a number-looking value fails a number/integer type check, and what to write instead."""
    types = error.validator_value if isinstance(error.validator_value, list) else [error.validator_value]
    numeric = "number" in types or "integer" in types
    integer_only = "integer" in types and "number" not in types
    value = error.instance
    if numeric and isinstance(value, str) and _NUMBER_RE.fullmatch(value.strip()):
        spelling = _yaml11_spelling(value, integer_only)
        if "e" in value.lower():  # the YAML 1.1 trap: 2e-4 and 1.0e4 are text there, 2.0e-4 is a number
            return f" (YAML 1.1 reads {value} as text; write {spelling})"
        return f" (a quoted number is text; write {spelling} without quotes)"
    if integer_only and isinstance(value, float) and math.isfinite(value) and value.is_integer():
        return f" (write the integer {int(value)})"
    return ""


def _format_error(error: Any, source: str) -> str:
    import jsonschema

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
    if error.validator == "type":
        return f"{source}: {where}: {error.message}{_type_hint(error)}"
    if error.validator == "not" and isinstance(error.validator_value, dict) and "const" in error.validator_value:
        return f"{source}: {where}: the name {error.instance!r} is reserved"  # variants.base: base = no variant
    if error.validator in ("oneOf", "anyOf") and error.context:
        # jsonschema only says "not valid under any of the given schemas": report why the
        # alternative that fits best fails (e.g. "10 is less than the minimum of 16")
        nullable = any(isinstance(alt, dict) and alt.get("type") == "null" for alt in error.validator_value)
        causes = [e for e in error.context if not (e.validator == "type" and e.validator_value == "null")]
        best = jsonschema.exceptions.best_match(causes or error.context)
        return _format_error(best, source) + (f" ({where} may also be null)" if nullable else "")
    return f"{source}: {where}: {error.message}"


def _fill_defaults(schema: Mapping[str, Any], instance: Any, root: Mapping[str, Any]) -> None:
    """Insert schema ``default`` values for missing object properties (recursively, also in the
    entries of an ``additionalProperties`` mapping, as Snakemake's validate does)."""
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
    properties = schema.get("properties", {})
    for key, sub in properties.items():
        if key not in instance:
            if "default" in sub:
                instance[key] = copy.deepcopy(sub["default"])
            elif sub.get("type") == "object" and sub.get("properties"):
                instance[key] = {}
        if key in instance:
            _fill_defaults(sub, instance[key], root)
    extra = schema.get("additionalProperties")
    if isinstance(extra, dict):
        for key, value in instance.items():
            if key not in properties:
                _fill_defaults(extra, value, root)


@functools.lru_cache(maxsize=1)
def _validator_class() -> Any:
    """Draft 2020-12 where ``integer`` means a Python int (not a bool, not an integral float:
    JSON Schema calls 128.0 an integer, but ``torch.empty(128.0)`` raises a TypeError)."""
    import jsonschema

    checker = jsonschema.Draft202012Validator.TYPE_CHECKER.redefine(
        "integer", lambda _checker, value: isinstance(value, int) and not isinstance(value, bool))
    return jsonschema.validators.extend(jsonschema.Draft202012Validator, type_checker=checker)


def _non_finite(tree: Any, where: str = "") -> Iterator[tuple[str, float]]:
    """(key path, value) of every NaN or infinite float in a params tree."""
    if isinstance(tree, float):
        if not math.isfinite(tree):
            yield where or "<top level>", tree
    elif isinstance(tree, dict):
        for key, value in tree.items():
            yield from _non_finite(value, f"{where}.{key}" if where else str(key))
    elif isinstance(tree, list):
        for i, value in enumerate(tree):
            yield from _non_finite(value, f"{where}.{i}" if where else str(i))


def validate_params(params: dict, source: str = "params.yaml", schema: dict | None = None) -> dict:
    """Validate ``params`` in place against the schema (defaults filled in) and return it.

    Besides the schema: an ``integer`` must be a Python int, and no number may be NaN or
    infinite (NaN passes every JSON Schema range). Raises :class:`ConfigError` listing every
    violation with its key path.
    """
    schema = schema or load_schema()
    if not isinstance(params, dict):
        raise ConfigError(f"{source}: the top level must be a mapping, got {type(params).__name__}")
    _fill_defaults(schema, params, schema)
    validator = _validator_class()(schema)
    errors = sorted(validator.iter_errors(params), key=lambda e: list(map(str, e.absolute_path)))
    messages = [_format_error(e, source) for e in errors]
    reported = {_key_path(e) for e in errors}  # -inf also fails a minimum: one message per key
    messages += [f"{source}: {where}: {value!r} is not allowed (NaN and infinity are not usable values)"
                 for where, value in _non_finite(params) if where not in reported]
    if messages:
        raise ConfigError("\n".join(messages))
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
    """Set ``params[a][b]... = value`` for ``dotted`` = ``"a.b..."``. A mapping value merges into an
    existing mapping (:func:`deep_merge`, as a variant's overrides do) instead of replacing it, so
    ``train={epochs: 1}`` keeps the other ``train`` values of the file and the variant."""
    keys = dotted.split(".")
    node = params
    for i, k in enumerate(keys[:-1]):
        if not isinstance(node.get(k), dict):
            close = [] if k in node else difflib.get_close_matches(k, [str(x) for x in node], n=1)
            hint = f" (did you mean {'.'.join(keys[:i] + [close[0]])!r}?)" if close else ""
            raise ConfigError(f"{source}: {dotted}: {k!r} is not a section{hint}")
        node = node[k]
    last = keys[-1]
    if isinstance(value, Mapping) and isinstance(node.get(last), Mapping):
        node[last] = deep_merge(node[last], value)
    else:
        node[last] = value


def parse_override(text: str) -> tuple[str, Any]:
    """Parse ``key.path=value``; the value is read as YAML, so ``1e-4``, ``true`` and ``[a, b]`` work.

    A number YAML 1.1 reads as text (``2e-4``: no dot) is taken as the number; ``nan`` and
    ``inf`` stay text (and the schema refuses them). A mapping value (``train={epochs: 1}``) is
    merged into the section, as a variant's overrides are (see :func:`load_params`). A value that
    is not valid YAML raises :class:`ConfigError` naming the override.
    """
    if "=" not in text:
        raise ConfigError(f"override {text!r}: expected KEY.PATH=VALUE")
    key, raw = text.split("=", 1)
    key = key.strip()
    if not all(key.split(".")):
        raise ConfigError(f"override {text!r}: KEY.PATH {key!r} has an empty part")
    value = parse_yaml(raw, f"override {text!r}", with_line=False, key_path=key)
    if isinstance(value, str) and _NUMBER_RE.fullmatch(value.strip()):
        # what the user means by 2e-4 (YAML 1.1 reads it as text): the number YAML 1.2 reads
        value = int(value) if value.strip().lstrip("+-").isdigit() else float(value)
    return key, value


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
        overrides: ``KEY.PATH=VALUE`` strings or a ``{dotted key: value}`` mapping applied last
            (after the variant). A mapping value merges into the section it names, as a variant's
            overrides do: ``train={epochs: 1}`` changes ``train.epochs`` only.
        validate_variants: also check that every declared variant yields valid params,
            so a misspelt key inside a variant fails at once.

    Returns:
        The validated dict with defaults filled in; ``params['_variant']`` records the variant.
    """
    path = Path(path) if path is not None else DEFAULT_PARAMS
    source = str(path)
    raw = load_yaml(path)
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
