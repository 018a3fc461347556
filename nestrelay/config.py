"""TOML configuration: loading, schema check and the typed sections the pipeline uses.

The schema is `nestrelay/config_schema.toml`: every section and key a config may carry, with its
default (the paper's learner); each value's type must match the default's (an int is accepted where
the default is a float). A config file may omit keys and may not add unknown ones. It may name a
preset it builds on with a top-level ``extends = "FILE"`` (relative to the file's folder): the chain is
merged over the defaults, root first, so a preset holds only the keys it changes. Value ranges are
checked by each module's own config dataclass. Errors are `UserError`s naming the file, the key and
what was wrong, so the CLI prints one line and exits with status 2.
"""

from __future__ import annotations

import copy
import hashlib
import json
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from nestrelay.errors import UserError

REPO_ROOT = Path(__file__).resolve().parent.parent
CONFIG_DIR = REPO_ROOT / "configs"
DEFAULT_CONFIG = CONFIG_DIR / "quick.toml"
DEMO_CONFIG = CONFIG_DIR / "demo.toml"   # nestrelay demo's: the product relays, evaluated at a demo's size
UNHASHED = ("report",)   # sections that change no result (the report's rows of other runs)
# keys added after runs were recorded, at the value that reproduces the behaviour before them: they enter
# the hash only when set otherwise, so a recorded run's hash still names its config
HASH_NEUTRAL = {"nested.train_noise_pu": [], "nested.select_start": 0}
SCHEMA_FILE = Path(__file__).resolve().with_name("config_schema.toml")
DEFAULTS = "defaults"     # the source named for a key no config file set
EXTENDS = "extends"       # the top-level key naming the preset a config builds on
# free-form tables keyed by relay name, replaced whole by a config (not merged key by key); the
# schema's inline tables (tests/test_config.py holds the two lists equal):
# key -> (what the values are, a value of their type, whether the table may be empty)
MAPPINGS = {"relay_lines": ("strings", "", False), "pickup_mult_relay": ("numbers", 0.0, True),
            "learner_pickup_mult_relay": ("numbers", 0.0, True), "supervision_mult_relay": ("numbers", 0.0, True)}


@dataclass(frozen=True)
class Config:
    """A validated configuration: the merged tree, where it came from and its hash."""

    data: dict
    path: str
    sources: dict = field(default_factory=dict, compare=False)   # dotted key -> the file that set it

    def section(self, name: str) -> dict:
        return copy.deepcopy(self.data[name])

    @property
    def sha256(self) -> str:
        """The hash of every key that can change a result: all but the ``UNHASHED`` sections (the report's rows
        of other runs) and the ``HASH_NEUTRAL`` keys at their neutral values, so a run's hash names what
        it computed."""
        data = {k: v for k, v in self.data.items() if k not in UNHASHED}
        for name, neutral in HASH_NEUTRAL.items():
            section, key = name.split(".")
            if data[section].get(key) == neutral:   # a copy of that section without the key
                data[section] = {k: v for k, v in data[section].items() if k != key}
        return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()

    def with_overrides(self, **sections) -> Config:
        """A copy with some keys replaced, e.g. ``with_overrides(nested={"seed": 3})``."""
        data, sources = copy.deepcopy(self.data), dict(self.sources)
        for name, values in sections.items():
            _check_tree(values, data[name], f"{name}", "<override>")
            _merge(data[name], values, sources, "<override>", name)
        return Config(data, self.path, sources)

    def provenance(self) -> dict:
        """``{dotted key: {"value": v, "from": file}}`` for every key of the merged config (the file
        that set it last, or ``"defaults"``: nestrelay/config_schema.toml)."""
        return {key: {"value": value, "from": self.sources.get(key, DEFAULTS)} for key, value in _leaves(self.data)}


def _read_toml(path: Path) -> dict:
    try:
        with path.open("rb") as f:
            return tomllib.load(f)
    except FileNotFoundError:
        raise UserError(f"config file not found: {path}") from None
    except tomllib.TOMLDecodeError as exc:
        raise UserError(f"config file {path} is not valid TOML: {exc}") from None
    except UnicodeDecodeError:
        raise UserError(f"config file {path} is not valid TOML: not UTF-8 text") from None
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


def _finite(value) -> bool:
    """No nan or inf anywhere in a value (TOML has both; no config key means either)."""
    if isinstance(value, float):
        return math.isfinite(value)
    if isinstance(value, list | dict):
        return all(_finite(v) for v in (value.values() if isinstance(value, dict) else value))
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
        if not _finite(value):
            raise UserError(f"{path}: config key '{name}' must be finite, got {value!r}")


def _merge(base: dict, values: dict, sources: dict, source: str, where: str = "") -> None:
    for key, value in values.items():
        name = f"{where}.{key}" if where else key
        if isinstance(value, dict) and isinstance(base.get(key), dict) and key not in MAPPINGS:
            _merge(base[key], value, sources, source, name)
        else:
            base[key] = copy.deepcopy(value)
            sources[name] = source


def _leaves(tree: dict, where: str = ""):
    for key, value in tree.items():
        name = f"{where}.{key}" if where else key
        if isinstance(value, dict) and key not in MAPPINGS:
            yield from _leaves(value, name)
        else:
            yield name, value


def _chain(path: Path) -> list[tuple[Path, dict]]:
    """``path`` and the presets it extends, root first, each file's own values (``extends`` removed)."""
    chain: list[tuple[Path, dict]] = []
    seen: list[Path] = []
    while True:
        if path.resolve() in seen:
            loop = " -> ".join(str(p) for p, _ in reversed(chain))
            raise UserError(f"config 'extends' cycle: {loop} -> {path}")
        seen.append(path.resolve())
        try:
            values = _read_toml(path)
        except UserError as exc:
            if not chain:
                raise
            raise UserError(f"{exc} (extended by {chain[-1][0]})") from None
        parent = values.pop(EXTENDS, None)
        chain.append((path, values))
        if parent is None:
            return chain[::-1]
        if not isinstance(parent, str) or not parent:
            raise UserError(f"{path}: config key '{EXTENDS}' must be a file name (a string)")
        path = path.parent / parent


def load_config(path: str | Path | None = None, seed: int | None = None) -> Config:
    """Load a config file (and the presets it extends) over the defaults; ``seed`` overrides ``nested.seed``."""
    path = Path(path) if path is not None else DEFAULT_CONFIG
    schema = _read_toml(SCHEMA_FILE)
    data, sources = copy.deepcopy(schema), {}
    for file, values in _chain(path):
        _check_tree(values, schema, "", str(file))
        _merge(data, values, sources, str(file))
    if seed is not None:
        if seed < 0:
            raise UserError(f"--seed must be >= 0, got {seed}")
        data["nested"]["seed"] = seed
        sources["nested.seed"] = "--seed"
    return Config(data, str(path), sources)
