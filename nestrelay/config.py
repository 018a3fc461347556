"""TOML configuration: loading, schema check and the typed sections the pipeline uses.

The schema is the shipped `configs/paper.toml`: every section and key a config may carry is there,
and each value's type must match it (an int where the paper file has a float is accepted). A config
file may omit keys (they default to the paper values) but may not add unknown ones. Value ranges
are checked by each module's own config dataclass. Errors are `UserError`s naming the file, the
key and what was wrong, so the CLI prints one line and exits with status 2.
"""

from __future__ import annotations

import copy
import hashlib
import json
import tomllib
from dataclasses import dataclass
from pathlib import Path

from nestrelay.errors import UserError

REPO_ROOT = Path(__file__).resolve().parent.parent
CONFIG_DIR = REPO_ROOT / "configs"
DEFAULT_CONFIG = CONFIG_DIR / "quick.toml"
SCHEMA_CONFIG = CONFIG_DIR / "paper.toml"
# free-form tables keyed by relay name, replaced whole by a config (not merged key by key):
# key -> (what the values are, a value of their type, whether the table may be empty)
MAPPINGS = {"relay_lines": ("strings", "", False), "guide_pickup_mult_relay": ("numbers", 0.0, True),
            "label_pickup_mult_relay": ("numbers", 0.0, True)}


@dataclass(frozen=True)
class Config:
    """A validated configuration: the merged tree, where it came from and its hash."""

    data: dict
    path: str

    def section(self, name: str) -> dict:
        return copy.deepcopy(self.data[name])

    @property
    def sha256(self) -> str:
        return hashlib.sha256(json.dumps(self.data, sort_keys=True).encode()).hexdigest()

    def with_overrides(self, **sections) -> Config:
        """A copy with some keys replaced, e.g. ``with_overrides(nested={"seed": 3})``."""
        data = copy.deepcopy(self.data)
        for name, values in sections.items():
            _check_tree(values, data[name], f"{name}", "<override>")
            _merge(data[name], values)
        return Config(data, self.path)


def _read_toml(path: Path) -> dict:
    try:
        with path.open("rb") as f:
            return tomllib.load(f)
    except FileNotFoundError:
        raise UserError(f"config file not found: {path}") from None
    except tomllib.TOMLDecodeError as exc:
        raise UserError(f"config file {path} is not valid TOML: {exc}") from None
    except OSError as exc:
        raise UserError(f"cannot read config file {path}: {exc.strerror}") from None


def _type_ok(value, ref) -> bool:
    if isinstance(ref, bool):
        return isinstance(value, bool)
    if isinstance(ref, float):
        return isinstance(value, int | float) and not isinstance(value, bool)
    if isinstance(ref, int):
        return isinstance(value, int) and not isinstance(value, bool)
    if isinstance(ref, str):
        return isinstance(value, str)
    if isinstance(ref, list):
        if not isinstance(value, list):
            return False
        if ref and value:
            return all(_type_ok(v, ref[0]) for v in value)
        return True
    return True


def _check_tree(values: dict, schema: dict, where: str, path: str) -> None:
    for key, value in values.items():
        name = f"{where}.{key}" if where else key
        if not name.isprintable():  # keep the error one line: show control characters escaped
            name = name.encode("unicode_escape").decode("ascii")
        if key not in schema:
            raise UserError(f"{path}: unknown config key '{name}'")
        ref = schema[key]
        if key in MAPPINGS:
            kind, ref_value, may_be_empty = MAPPINGS[key]
            if not isinstance(value, dict) or not (value or may_be_empty) or not all(
                    isinstance(k, str) and _type_ok(v, ref_value) for k, v in value.items()):
                raise UserError(f"{path}: config key '{name}' must be a {'' if may_be_empty else 'non-empty '}"
                                f"table of {kind}")
        elif isinstance(ref, dict):
            if not isinstance(value, dict):
                raise UserError(f"{path}: config key '{name}' must be a table")
            _check_tree(value, ref, name, path)
        elif not _type_ok(value, ref):
            raise UserError(f"{path}: config key '{name}' has the wrong type "
                            f"(got {type(value).__name__} {value!r}, expected {type(ref).__name__})")


def _merge(base: dict, values: dict) -> None:
    for key, value in values.items():
        if isinstance(value, dict) and isinstance(base.get(key), dict) and key not in MAPPINGS:
            _merge(base[key], value)
        else:
            base[key] = copy.deepcopy(value)


def load_config(path: str | Path | None = None, seed: int | None = None) -> Config:
    """Load a config file over the paper defaults; ``seed`` overrides ``nested.seed``."""
    path = Path(path) if path is not None else DEFAULT_CONFIG
    schema = _read_toml(SCHEMA_CONFIG)
    values = _read_toml(path)
    _check_tree(values, schema, "", str(path))
    data = copy.deepcopy(schema)
    _merge(data, values)
    if seed is not None:
        if seed < 0:
            raise UserError(f"--seed must be >= 0, got {seed}")
        data["nested"]["seed"] = seed
    return Config(data, str(path))
