"""Property tests (hypothesis) of the readers a user or the bus can feed anything: the CAN frame decoder
and the frame check, the config loader, the export manifest reader and the key-file reader. Each must
give its result or the project's own error, in one line, and never another exception."""

import json
import math
import tempfile
import tomllib
from pathlib import Path

import can
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from emulator.can.codec import Codec
from emulator.can.errors import CanConfigError, MalformedFrame
from emulator.can.secoc import KEY_BYTES, KeyStore, Verdict, Verifier
from export.common import ExportError
from export.manifest import build_manifest, sha256, verify_artifact
from nestrelay.config import SCHEMA_FILE, load_config
from nestrelay.errors import UserError

SCHEMA = tomllib.loads(SCHEMA_FILE.read_text())
RELAYS = ("R1", "R2", "R3", "R4", "R5")
CONFIGS = Path(__file__).resolve().parent.parent / "configs"
FUZZ = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def one_line(exc: BaseException) -> None:
    text = str(exc)
    assert text and "\n" not in text, f"not one line: {text!r}"


# ---------------------------------------------------------------- TOML documents

def toml_value(v) -> str:
    """v as a TOML inline value (tables inline, strings as JSON strings: a TOML basic string)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return "nan" if math.isnan(v) else "inf" if v == math.inf else "-inf" if v == -math.inf else repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    return "{" + ", ".join(f"{json.dumps(k)} = {toml_value(x)}" for k, x in v.items()) + "}"


def toml_doc(doc: dict) -> str:
    return "".join(f"{json.dumps(k)} = {toml_value(v)}\n" for k, v in doc.items())


scalars = (st.booleans() | st.integers(-(2**63), 2**63 - 1) | st.floats() | st.text(max_size=12))
values = st.recursive(scalars, lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=6), c, max_size=3),
                      max_leaves=8)


def _schema_values(ref):
    """Values near a schema entry: its own type (often in range), or anything."""
    if isinstance(ref, dict):
        keys = st.sampled_from(sorted(ref)) | st.text(max_size=6) if ref else st.text(max_size=6)
        return st.dictionaries(keys, st.deferred(lambda: values), max_size=4) | st.dictionaries(
            st.sampled_from(sorted(ref)) if ref else st.text(max_size=6),
            st.one_of([_schema_values(r) for r in ref.values()]) if ref else values, max_size=4)
    if isinstance(ref, bool):
        return st.booleans() | values
    if isinstance(ref, int | float):
        return st.integers(-3, 100) | st.floats(-10, 1e3) | values
    if isinstance(ref, list):
        return st.lists(scalars, max_size=4) | values
    return values


extends = st.sampled_from([str(CONFIGS / "product.toml"), str(CONFIGS / "quick.toml"), "missing.toml", ""]) | values
config_docs = st.fixed_dictionaries(
    {}, optional={**{name: _schema_values(ref) for name, ref in SCHEMA.items()}, "extends": extends, "junk": values})


@FUZZ
@given(doc=config_docs)
def test_config_loader_loads_or_says_what_is_wrong(doc):
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "fuzz.toml"
        path.write_text(toml_doc(doc))
        try:
            config = load_config(path)
        except UserError as exc:
            one_line(exc)
        else:
            assert set(config.data) == set(SCHEMA)


@FUZZ
@given(text=st.text(max_size=200) | st.binary(max_size=200))
@example(text=b"\x80")   # found: not UTF-8 (tomllib's UnicodeDecodeError escaped the loader)
def test_config_loader_refuses_any_text_in_one_line(text):
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "fuzz.toml"
        path.write_bytes(text if isinstance(text, bytes) else text.encode("utf-8", "surrogatepass"))
        try:
            load_config(path)
        except UserError as exc:
            one_line(exc)


# ---------------------------------------------------------------- CAN frames

CODEC = Codec.default()


def _key_store() -> KeyStore:
    """Distinct keys per node and kind (KeyStore refuses repeats), deterministic."""
    counter = iter(range(1, 1000))
    return KeyStore.generate(RELAYS, rng_bytes=lambda n: bytes([next(counter)]) * n)


frames = st.builds(
    can.Message, arbitration_id=st.integers(0, 0x7FF) | st.integers(0, 0x1FFFFFFF),
    data=st.binary(max_size=64), is_extended_id=st.booleans(), is_remote_frame=st.booleans(),
    is_error_frame=st.booleans(), is_fd=st.booleans(), dlc=st.none() | st.integers(0, 64))


@FUZZ
@given(frame=frames)
def test_frame_decoder_decodes_or_calls_it_malformed(frame):
    try:
        msg = CODEC.decode(frame)
    except MalformedFrame as exc:
        one_line(exc)
    else:
        assert CODEC.payload(msg) == bytes(frame.data)   # a decoded frame is exactly its encoding


@FUZZ
@given(frame=frames, t_rx_s=st.floats(0, 1e6))
def test_frame_check_gives_a_verdict_for_any_frame(frame, t_rx_s):
    verifier = Verifier(_key_store())
    verdict, msg = verifier.check_frame(frame, t_rx_s)
    assert isinstance(verdict, Verdict)
    assert (msg is None) == (verdict is Verdict.MALFORMED)


# ---------------------------------------------------------------- manifest

json_values = st.recursive(st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=8),
                           lambda c: st.lists(c, max_size=3) | st.dictionaries(st.text(max_size=8), c, max_size=3),
                           max_leaves=10)
ARTIFACT = b"artifact bytes"
manifests = (json_values.map(json.dumps)
             | st.fixed_dictionaries({"artifacts": st.dictionaries(
                 st.sampled_from(["a.bin", "b.bin"]) | st.text(max_size=5),
                 json_values | st.fixed_dictionaries({"sha256": st.sampled_from([sha256(ARTIFACT), "00"]) | json_values,
                                                      "bytes": json_values}), max_size=3)}).map(json.dumps)
             | st.text(max_size=60))


@FUZZ
@given(manifest=manifests, name=st.sampled_from(["a.bin", "b.bin"]))
@example(manifest="", name="a.bin")        # found: not JSON (JSONDecodeError escaped)
@example(manifest="null", name="a.bin")    # found: not an object (AttributeError)
@example(manifest='{"artifacts": {"a.bin": 1}}', name="a.bin")   # an entry that is not a table
def test_manifest_check_verifies_or_says_what_is_wrong(manifest, name):
    try:
        verify_artifact(manifest, name, ARTIFACT)
    except ExportError as exc:
        one_line(exc)


def test_manifest_check_accepts_its_own_manifest_and_refuses_other_bytes():
    manifest = build_manifest({"a.bin": ARTIFACT}, {}, {}, {}, versions={})
    verify_artifact(manifest, "a.bin", ARTIFACT)
    with pytest.raises(ExportError, match="does not match"):
        verify_artifact(manifest, "a.bin", ARTIFACT + b"!")


@FUZZ
@given(manifest=manifests | st.fixed_dictionaries({"parity": st.dictionaries(
    st.sampled_from(RELAYS) | st.text(max_size=4), json_values, max_size=2)}).map(json.dumps))
@example(manifest="null")                   # found: not an object (AttributeError)
@example(manifest='{"parity": [1]}')        # parity not a table
@example(manifest='{"parity": {"\\u0000": 1}}')   # found: a relay name with a NUL (ValueError)
@example(manifest='{"parity": {"\\n": 1}}')       # found: a relay name with a newline (two-line error)
def test_export_folder_reader_loads_or_says_what_is_wrong(manifest):
    from nestrelay.export_stage import load_firmware_policies

    with tempfile.TemporaryDirectory() as tmp:
        (Path(tmp) / "manifest.json").write_text(manifest)
        try:
            policies = load_firmware_policies(Path(tmp))
        except UserError as exc:
            one_line(exc)
        else:
            assert policies == {}   # no artifacts in the folder: only an empty parity list loads


# ---------------------------------------------------------------- key files

hex_keys = st.text("0123456789abcdefABCDEF", min_size=2 * KEY_BYTES, max_size=2 * KEY_BYTES)
key_tables = st.dictionaries(st.sampled_from(RELAYS) | st.text(max_size=4), hex_keys | values, max_size=6)
key_docs = st.fixed_dictionaries({}, optional={"keys": key_tables | values, "breaker_keys": key_tables | values,
                                               "extra": values})


@FUZZ
@given(doc=key_docs)
def test_key_file_reader_loads_or_says_what_is_wrong(doc):
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "keys.toml"
        path.write_text(toml_doc(doc))
        try:
            keys = KeyStore.load(path, RELAYS)
        except CanConfigError as exc:
            one_line(exc)
        else:
            assert keys.relays == RELAYS


@FUZZ
@given(text=st.binary(max_size=200))
def test_key_file_reader_refuses_any_bytes_in_one_line(text):
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "keys.toml"
        path.write_bytes(text)
        try:
            KeyStore.load(path, RELAYS)
        except CanConfigError as exc:
            one_line(exc)


def test_generated_key_file_round_trips():
    keys = _key_store()
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "keys.toml"
        path.write_text(keys.to_toml())
        assert KeyStore.load(path, RELAYS).to_toml() == keys.to_toml()
