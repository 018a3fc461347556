"""The catalogue of bad input: every kind of input a user gives nestrelay (config files, flags,
checkpoints, exports, key files, feeder files, candump logs), each spoiled one way, with the one error
line it gets. tests/test_bad_input.py runs every case through the real command line (exit status 2,
that one line on stderr, no file written); ``markdown()`` is docs/bad_inputs.md, which

    .venv/bin/python -m nestrelay.bad_inputs        # rewrites docs/bad_inputs.md

writes. A case's command line and its message may name ``{tmp}`` (the case's own folder, where it
runs), ``{pol}`` (a copy there of a good policies folder with its ``export/``) and ``{repo}``.
"""

from __future__ import annotations

import hashlib
import json
import re
import shutil
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
DOC = REPO / "docs" / "bad_inputs.md"
QUICK = "{repo}/configs/quick.toml"
# a case's program -> how a user runs it
PROGRAMS = {"nestrelay": "nestrelay", "capture_replay": "hil_scripts/capture_replay.py",
            "hil_run": "hil_scripts/hil_run.py", "cgen": "python -m emulator.can.cgen"}
WITH_SUBCOMMANDS = ("nestrelay", "capture_replay")   # their error line names the subcommand


@dataclass
class Workspace:
    """A case's folder; ``good`` is a policies folder with its export that ``pol`` copies."""

    tmp: Path
    good: Path | None = None

    @property
    def pol(self) -> Path:
        folder = self.tmp / "pol"
        if not folder.exists():
            shutil.copytree(self.good, folder)
        return folder

    def write(self, name: str, data: str | bytes) -> Path:
        path = self.tmp / name
        path.parent.mkdir(parents=True, exist_ok=True)
        if isinstance(data, str):
            path.write_text(data.replace("{repo}", str(REPO)).replace("{tmp}", str(self.tmp)))
        else:
            path.write_bytes(data)
        return path

    def places(self) -> dict:
        return {"tmp": str(self.tmp), "pol": str(self.tmp / "pol"), "repo": str(REPO)}


@dataclass(frozen=True)
class Case:
    input: str                      # the kind of input
    wrong: str                      # what is wrong with it
    argv: tuple[str, ...]           # the command line after ``nestrelay`` (or the script's name)
    message: str                    # the error line, after "<prog>: error: "
    setup: Callable[[Workspace], None] | None = field(default=None, compare=False)
    script: str = "nestrelay"       # the program: a key of PROGRAMS


def config(text: str) -> Callable[[Workspace], None]:
    """A case's config file ``{tmp}/bad.toml``, extending the quick preset unless it says otherwise."""
    body = text if "extends" in text or text.startswith("!") else f'extends = "{QUICK}"\n{text}'
    return lambda ws: ws.write("bad.toml", body.removeprefix("!"))


def _feeder(edit: Callable[[Path], None]) -> Callable[[Workspace], None]:
    """A copy of the IEEE 34 feeder files in ``{tmp}/feeder``, changed by ``edit``, and a config naming it."""
    def setup(ws: Workspace) -> None:
        folder = ws.tmp / "feeder"
        shutil.copytree(REPO / "emulator" / "feeders" / "ieee34", folder)
        edit(folder)
        config('[feeder]\ndss = "{tmp}/feeder/Master.dss"\n')(ws)
    return setup


def _replace(name: str, old: str, new: str) -> Callable[[Path], None]:
    def edit(folder: Path) -> None:
        text = (folder / name).read_text()
        assert old in text, (name, old)
        (folder / name).write_text(text.replace(old, new, 1))
    return edit


def _checkpoint(relay: str = "R5", n_obs: int = 26, meta: dict | None = None, feeder: str | None = None):
    """A policies folder ``{tmp}/p`` with one untrained checkpoint ``policy_<relay>``."""
    def setup(ws: Workspace) -> None:
        import torch

        from trainer.networks import ObsNormalizer, QNetwork, save_checkpoint

        good = json.loads((ws.good / "policy_R5.json").read_text())["metadata"]["feeder_sha256"]
        torch.manual_seed(0)
        save_checkpoint(ws.tmp / "p" / f"policy_{relay}", QNetwork(n_obs), ObsNormalizer.identity(n_obs),
                        meta or {"relay": relay, "feeder_sha256": feeder or good})
    return setup


def _spoil_pt(how: str) -> Callable[[Workspace], None]:
    """The copied policies' policy_R5.pt truncated (``cut``: the metadata's hash left; ``cut-rehash``:
    the hash made to match), or its .json removed or not JSON."""
    def setup(ws: Workspace) -> None:
        pt, js = ws.pol / "policy_R5.pt", ws.pol / "policy_R5.json"
        if how.startswith("cut"):
            pt.write_bytes(pt.read_bytes()[:1000])
        if how == "cut-rehash":
            doc = json.loads(js.read_text())
            doc["sha256"] = hashlib.sha256(pt.read_bytes()).hexdigest()
            js.write_text(json.dumps(doc))
        if how == "no-json":
            js.unlink()
        if how == "bad-json":
            js.write_text("{")
    return setup


def _export(edit: Callable[[Path], None], rehash: bool = False) -> Callable[[Workspace], None]:
    """The copied export folder changed by ``edit(folder)``; ``rehash``: the manifest's hashes made to
    match again (a tamperer who rewrites the manifest too)."""
    def setup(ws: Workspace) -> None:
        folder = ws.pol / "export"
        edit(folder)
        if rehash:
            doc = json.loads((folder / "manifest.json").read_text())
            for name, entry in doc["artifacts"].items():
                entry["sha256"] = hashlib.sha256((folder / name).read_bytes()).hexdigest()
            (folder / "manifest.json").write_text(json.dumps(doc))
    return setup


def _put(name: str, data: str | bytes) -> Callable[[Path], None]:
    def edit(folder: Path) -> None:
        path = folder / name
        path.write_bytes(data if isinstance(data, bytes) else data.encode())
    return edit


def _append(name: str, data: str) -> Callable[[Path], None]:
    def edit(folder: Path) -> None:
        (folder / name).write_bytes((folder / name).read_bytes() + data.encode())
    return edit


def _summary(drop: str) -> Callable[[Path], None]:
    def edit(folder: Path) -> None:
        doc = json.loads((folder / "summary_R3.json").read_text())
        del doc[drop]
        (folder / "summary_R3.json").write_text(json.dumps(doc))
    return edit


def _keys(edit: Callable[[str], str]) -> Callable[[Workspace], None]:
    """A key file ``{tmp}/keys.toml``: a good one for the section's relays, changed by ``edit``."""
    def setup(ws: Workspace) -> None:
        from emulator.can.secoc import KeyStore

        ws.pol   # noqa: B018 - the policies the emulate command is given
        fill = iter(range(1, 99))       # key k: the byte k, 16 times (distinct and easy to edit)
        keys = KeyStore.generate(["R1", "R2", "R3", "R4", "R5"], rng_bytes=lambda n: bytes([next(fill)] * n)).to_toml()
        ws.write("keys.toml", edit(keys))
    return setup


def _dbc(old: str, new: str) -> Callable[[Workspace], None]:
    """The package's DBC with one change, as ``{tmp}/bad.dbc``."""
    def setup(ws: Workspace) -> None:
        text = (REPO / "emulator" / "can" / "nestrelay.dbc").read_text()
        assert old in text, old
        ws.write("bad.dbc", text.replace(old, new, 1))
    return setup


def _with_pol(ws: Workspace) -> None:
    ws.pol   # noqa: B018 - make the copy


EMU = ("emulate", "--policies", "{pol}", "--episodes", "1", "--class", "no_fault", "--no-progress")
TRAIN = ("train", "--config", "{tmp}/bad.toml", "--out", "{tmp}/o", "--no-progress")
FAULT = ("plant", "fault", "--config", "{tmp}/bad.toml", "--bus", "838", "--type", "BG")
KEYS = (*EMU, "--keys", "{tmp}/keys.toml")
LOG = "(1.000000) vcan0 010#0102030405060708\n"

CASES: tuple[Case, ...] = (
    # config files and their keys
    Case("config file", "not TOML", TRAIN,
         "config file {tmp}/bad.toml is not valid TOML: Expected ']' at the end of a table declaration (at "
         "line 2, column 5)",
         config("[dqn\nbatch_size = 64\n")),
    Case("config file", "not UTF-8", TRAIN,
         "config file {tmp}/bad.toml is not valid TOML: not UTF-8 text",
         lambda ws: ws.write("bad.toml", b"[dqn]\nbatch_size = 64 # \xff\n")),
    Case("config file", "missing", ("train", "--config", "{tmp}/none.toml"),
         "config file not found: {tmp}/none.toml"),
    Case("config file", "a folder", ("train", "--config", "{tmp}"),
         "cannot read config file {tmp}: Is a directory"),
    Case("config key", "unknown key", TRAIN,
         "{tmp}/bad.toml: unknown config key 'dqn.batchsize'",
         config("[dqn]\nbatchsize = 64\n")),
    Case("config key", "unknown section", TRAIN,
         "{tmp}/bad.toml: unknown config key 'dqm'",
         config("[dqm]\nx = 1\n")),
    Case("config key", "wrong type (a string for an integer)", TRAIN,
         "{tmp}/bad.toml: config key 'dqn.batch_size' has the wrong type (got str '64', expected int)",
         config('[dqn]\nbatch_size = "64"\n')),
    Case("config key", "wrong type (a number for a table)", TRAIN,
         "{tmp}/bad.toml: config key 'dqn' must be a table",
         config("dqn = 3\n")),
    Case("config key", "a relay table of strings for numbers", TRAIN,
         "{tmp}/bad.toml: config key 'teacher.pickup_mult_relay' must be a table of numbers",
         config('[teacher]\npickup_mult_relay = { R1 = "x" }\n')),
    Case("config key", "not a number (nan)", TRAIN,
         "{tmp}/bad.toml: config key 'dqn.learning_rate' must be finite, got nan",
         config("[dqn]\nlearning_rate = nan\n")),
    Case("config key", "infinite", TRAIN,
         "{tmp}/bad.toml: config key 'dqn.gamma' must be finite, got inf",
         config("[dqn]\ngamma = inf\n")),
    Case("config key", "out of range ([dqn])", TRAIN,
         "{tmp}/bad.toml: [dqn] learning_rate must be > 0, got -1.0",
         config("[dqn]\nlearning_rate = -1.0\n")),
    Case("config key", "out of range ([nested])", TRAIN,
         "{tmp}/bad.toml: nested.episodes_per_relay must be >= 1, got 0",
         config("[nested]\nepisodes_per_relay = 0\n")),
    Case("config key", "out of range ([sampling])", TRAIN,
         "{tmp}/bad.toml: sampling.samples_per_cycle: expected an integer >= 4, got 0",
         config("[sampling]\nsamples_per_cycle = 0\n")),
    Case("config key", "out of range ([waveform])", TRAIN,
         "{tmp}/bad.toml: waveform.adc_bits: must be in 2..16 (int16 codes), got 0",
         config("[waveform]\nadc_bits = 0\n")),
    Case("config key", "out of range ([scenario])", TRAIN,
         "{tmp}/bad.toml: scenario.p_no_fault: probability must be in [0, 1], got 2.0",
         config("[scenario]\np_no_fault = 2.0\n")),
    Case("config key", "out of range ([evaluation])",
         ("evaluate", "--config", "{tmp}/bad.toml", "--policies", "{pol}", "--no-progress"),
         "{tmp}/bad.toml: evaluation: episodes_per_class, horizon_cycles and batch must be > 0",
         lambda ws: (_with_pol(ws), config("[evaluation]\nepisodes_per_class = 0\n")(ws))),
    Case("config key", "out of range ([emulator])", (*EMU, "--config", "{tmp}/bad.toml"),
         "{tmp}/bad.toml: emulator.bitrate: a classic CAN rate in 10 kbit/s .. 1 Mbit/s, got 5",
         lambda ws: (_with_pol(ws), config("[emulator]\nbitrate = 5\n")(ws))),
    Case("config key", "a relay line that is not a line of the feeder", TRAIN,
         "{tmp}/bad.toml: feeder.relay_lines: R2's line 'L999' is not a line of "
         "{repo}/emulator/feeders/ieee34/Master.dss",
         config('[feeder.relay_lines]\nR1 = "L1"\nR2 = "L999"\n')),
    Case("config 'extends'", "a loop", TRAIN,
         "config 'extends' cycle: {tmp}/a.toml -> {tmp}/bad.toml -> {tmp}/bad.toml",
         lambda ws: (ws.write("a.toml", 'extends = "bad.toml"\n'),
                                                             ws.write("bad.toml", 'extends = "a.toml"\n'))),
    Case("config 'extends'", "a missing file", TRAIN,
         "config file not found: {tmp}/nowhere.toml (extended by {tmp}/bad.toml)",
         config('!extends = "nowhere.toml"\n')),
    Case("config 'extends'", "not a file name", TRAIN,
         "{tmp}/bad.toml: config key 'extends' must be a file name (a string)",
         config("!extends = 3\n")),
    Case("config 'extends'", "a preset that is not TOML", TRAIN,
         "config file {tmp}/a.toml is not valid TOML: Expected ']' at the end of a table declaration (at line "
         "1, column 3) (extended by {tmp}/bad.toml)",
         lambda ws: (ws.write("a.toml", "[x\n"), ws.write("bad.toml", 'extends = "a.toml"\n'))),
    # feeder files (the OpenDSS files [feeder] dss names)
    Case("feeder file", "missing", FAULT,
         "feeder file not found: {tmp}/nowhere/Master.dss",
         config('[feeder]\ndss = "{tmp}/nowhere/Master.dss"\n')),
    Case("feeder file", "a Redirect to a missing file", FAULT,
         'malformed feeder file {tmp}/feeder/Master.dss: (#243) Redirect file not found: "Lines2.dss" [file: '
         '"{tmp}/feeder/Master.dss", line: 12]',
         _feeder(_replace("Master.dss", "Redirect Lines.dss", "Redirect Lines2.dss"))),
    Case("feeder file", "an unknown property", FAULT,
         'malformed feeder file {tmp}/feeder/Master.dss: (#110) Unknown parameter "Lenght" (value "2.58") for '
         'object "Line.l1" [file: "{tmp}/feeder/Lines.dss", line: 3] [file: "{tmp}/feeder/Master.dss", line: '
         "12]",
         _feeder(_replace("Lines.dss", "LineCode=300 Length=2.58", "LineCode=300 Lenght=2.58"))),
    Case("feeder file", "an unknown line code", FAULT,
         'malformed feeder file {tmp}/feeder/Master.dss: (#401) Line.l1.LineCode: LineCode object "999" not '
         'found. [file: "{tmp}/feeder/Lines.dss", line: 3] [file: "{tmp}/feeder/Master.dss", line: 12]',
         _feeder(_replace("Lines.dss", "LineCode=300 Length=2.58", "LineCode=999 Length=2.58"))),
    Case("feeder file", "not a number", FAULT,
         "malformed feeder file {tmp}/feeder/Master.dss: (#303) Error 303 Reported From OpenDSS Intrinsic "
         "Function: ProcessCommand: Exception Raised While Processing DSS Command: New Line.L1 Phases=3 "
         "Bus1=800.1.2.3 Bus2=802.1.2.3 LineCode=300 Length=abc units=kft Error Description: Invalid inline "
         'math entry: "abc" Probable Cause: Error in command string or circuit data. [file: '
         '"{tmp}/feeder/Lines.dss", line: 3] [file: "{tmp}/feeder/Master.dss", line: 12]',
         _feeder(_replace("Lines.dss", "Length=2.58", "Length=abc"))),
    Case("feeder file", "binary garbage", FAULT,
         "malformed feeder file {tmp}/feeder/Lines.dss: not text (OpenDSS scripts are plain text)",
         _feeder(lambda f: (f / "Lines.dss").write_bytes(bytes(range(256)) * 4))),
    Case("feeder file", "no circuit", FAULT,
         'malformed feeder file {tmp}/feeder/Master.dss: (#265) You Must Create a circuit first: "new '
         'circuit.yourcktname" [file: "{tmp}/feeder/LineCodes.dss", line: 3] [file: "{tmp}/feeder/Master.dss", '
         "line: 10]",
         _feeder(_replace("Master.dss", "New Circuit.ieee34", "! New Circuit.ieee34"))),
    Case("feeder file", "the relays' line missing", TRAIN,
         "{tmp}/bad.toml: feeder.relay_lines: R1's line 'L19' is not a line of {tmp}/feeder/Master.dss",
         _feeder(_replace("Lines.dss", "New Line.L19 ", "New Line.L19x "))),
    # command-line flags
    Case("--class", "unknown class", (*EMU[:-3], "--class", "bogus"),
         "argument --class: invalid choice: 'bogus' (choose from 'local_fault', 'backup', 'remote_fault', "
         "'no_fault', 'all') (see nestrelay emulate --help)"),
    Case("--bus", "unknown bus", (*EMU, "--bus", "can9"),
         "argument --bus: invalid choice: 'can9' (choose from 'virtual', 'socketcan', 'udp_multicast') (see "
         "nestrelay emulate --help)"),
    Case("--bus", "socketcan without --channel", (*EMU, "--bus", "socketcan"),
         "--bus socketcan needs --channel (e.g. vcan0)",
         _with_pol),
    Case("--channel", "no such CAN interface", (*EMU, "--bus", "socketcan", "--channel", "nosuchcan0"),
         "socketcan channel nosuchcan0: cannot open it (<os error>)",
         _with_pol),
    Case("--clock", "unknown clock", (*EMU, "--clock", "sundial"),
         "argument --clock: invalid choice: 'sundial' (choose from 'virtual', 'realtime') (see nestrelay "
         "emulate --help)"),
    Case("--episodes", "zero", (*EMU[:4], "0", *EMU[5:]),
         "--episodes must be >= 1, got 0",
         _with_pol),
    Case("--episodes", "not a number", (*EMU[:4], "many", *EMU[5:]),
         "argument --episodes: invalid int value: 'many' (see nestrelay emulate --help)"),
    Case("--inject", "unknown kind", (*EMU, "--inject", "meteor"),
         "--inject 'meteor': unknown kind 'meteor' (expected one of loss, corrupt, breaker-fail, silent, "
         "noise, saturation, delay, forge, replay, stale, flood, masquerade)",
         _with_pol),
    Case("--inject", "a probability above 1", (*EMU, "--inject", "loss=2"),
         "--inject 'loss=2': a probability in [0, 1]",
         _with_pol),
    Case("--inject", "not a number", (*EMU, "--inject", "noise=lots"),
         "--inject 'noise=lots': 'lots' is not a number",
         _with_pol),
    Case("--inject", "no value", (*EMU, "--inject", "delay"),
         "--inject 'delay': delay needs a value (delay=...)",
         _with_pol),
    Case("--inject", "a value for an attack", (*EMU, "--inject", "forge=1"),
         "--inject 'forge=1': forge takes no value",
         _with_pol),
    Case("--inject", "an unknown relay", (*EMU, "--inject", "silent=R9"),
         "--inject 'silent=R9': no relay 'R9' (relays: R1, R2, R3, R4, R5)",
         _with_pol),
    Case("--inject", "a kind twice", (*EMU, "--inject", "loss=0.1", "--inject", "loss=0.2"),
         "--inject: each kind at most once",
         _with_pol),
    Case("--inject", "saturation 0", (*EMU, "--inject", "saturation=0"),
         "--inject 'saturation=0': a fraction of full scale in (0, 1]",
         _with_pol),
    Case("--log", "in a missing folder", (*EMU, "--log", "{tmp}/nowhere/run.log"),
         "--log {tmp}/nowhere/run.log: no such folder {tmp}/nowhere",
         _with_pol),
    Case("--policies", "missing folder (emulate)", ("emulate", "--policies", "{tmp}/nope"),
         "--policies: no such folder {tmp}/nope"),
    Case("--policies", "missing folder (evaluate)", ("evaluate", "--policies", "{tmp}/nope"),
         "--policies: no such folder {tmp}/nope"),
    Case("--policies", "missing folder (export)", ("export", "--policies", "{tmp}/nope"),
         "--policies: no such folder {tmp}/nope"),
    Case("--policies", "missing folder (diagnose)", ("diagnose", "--policies", "{tmp}/nope", "--relay", "R5"),
         "--policies: no such folder {tmp}/nope"),
    Case("--policies", "a folder without policies", ("export", "--policies", "{tmp}"),
         "no policies (policy_<relay>.pt) in {tmp}"),
    Case("--policies", "no export (emulate)", ("emulate", "--policies", "{tmp}/p", "--episodes", "1"),
         "--policies: no export in {tmp}/p/export (run nestrelay export first)",
         _checkpoint()),
    Case("--parity-obs", "too few", ("export", "--policies", "{pol}", "--parity-obs", "5"),
         "--parity-obs must be >= 100, got 5",
         _with_pol),
    Case("--security-hours", "negative", ("evaluate", "--policies", "{pol}", "--security-hours", "-1"),
         "--security-hours must be a finite number >= 0, got -1.0",
         _with_pol),
    Case("--workers", "zero", ("evaluate", "--policies", "{pol}", "--workers", "0"),
         "--workers must be >= 1, got 0",
         _with_pol),
    Case("--compare", "missing file", ("evaluate", "--policies", "{pol}", "--compare", "{tmp}/nope.json"),
         "--compare {tmp}/nope.json: cannot read it as JSON (FileNotFoundError)",
         _with_pol),
    Case("--compare", "not a Table V file", ("evaluate", "--policies", "{pol}", "--compare", "{tmp}/t.json"),
         "--compare {tmp}/t.json: not a Table V file (failure_rates of rl for local_fault, backup, remote_fault, "
         "no_fault, config, config_sha256 and seed)",
         lambda ws: (_with_pol(ws), ws.write("t.json", '{"failure_rates": {}}'))),
    Case("--seeds", "zero", ("train", "--seeds", "0", "--out", "{tmp}/o"),
         "--seeds must be >= 1, got 0"),
    Case("--seed", "negative", ("train", "--seed", "-1", "--out", "{tmp}/o"),
         "--seed must be >= 0, got -1"),
    Case("--out", "a file",
         ("evaluate", "--policies", "{pol}", "--out", "{tmp}/f", "--no-progress", "--episodes", "1"),
         "--out: {tmp}/f is not a folder",
         lambda ws: (_with_pol(ws), ws.write("f", "x"))),
    Case("--relay", "unknown relay", ("diagnose", "--policies", "{pol}", "--relay", "R9", "--episodes", "2"),
         "unknown relay 'R9' (expected one of R1, R2, R3, R4, R5)",
         _with_pol),
    Case("--from/--to", "empty range",
         ("diagnose", "--policies", "{pol}", "--relay", "R5", "--from", "9", "--to", "3"),
         "--from 9 --to 3: need 0 <= from < to",
         _with_pol),
    Case("--noise-pu", "out of range", ("diagnose", "--policies", "{pol}", "--table", "--noise-pu", "2"),
         "--noise-pu must be in [0, 1), got 2.0",
         _with_pol),
    Case("--noise-pu", "without --table", ("diagnose", "--policies", "{pol}", "--relay", "R5", "--noise-pu", "0.01"),
         "--noise-pu and --baselines go with --table (without --trace)",
         _with_pol),
    Case("--type", "unknown fault type", ("plant", "fault", "--bus", "838", "--type", "XYZ"),
         "unknown fault type 'XYZ' (expected one of NONE, AG, BG, CG, AB, BC, CA, ABG, BCG, CAG, ABC, ABCG)"),
    Case("--rf", "negative", ("plant", "fault", "--bus", "838", "--rf", "-1"),
         "--rf must be a fault resistance >= 0 ohm, got -1.0"),
    Case("--load-scale", "not finite", ("plant", "fault", "--bus", "838", "--load-scale", "nan"),
         "--load-scale must be a finite number >= 0, got nan"),
    Case("--bus (plant)", "unknown bus", ("plant", "fault", "--bus", "999"),
         "--bus: unknown bus '999' in {repo}/emulator/feeders/ieee34/Master.dss"),
    Case("--at-line", "unknown line", ("plant", "fault", "--at-line", "L999", "--fraction", "0.5"),
         "--at-line: unknown line 'L999' in {repo}/emulator/feeders/ieee34/Master.dss"),
    Case("--fraction", "outside (0, 1)", ("plant", "fault", "--at-line", "L3", "--fraction", "1.5"),
         "fault fraction along line L3 must be in (0, 1), got 1.5"),
    Case("--open", "unknown relay", ("plant", "fault", "--type", "none", "--open", "R9"),
         "--open: unknown relay 'R9' (relays: R1, R2, R3, R4, R5)"),
    Case("plant diagram --out", "not a .png", ("plant", "diagram", "--out", "{tmp}/d.svg"),
         "plant diagram needs --out FILE.png"),
    Case("benchmark", "unknown benchmark", ("bench", "nonsense", "--out", "{tmp}/b"),
         "unknown benchmark 'nonsense' (expected one of plant, training, firmware, emulator)"),
    Case("subcommand", "unknown subcommand", ("frobnicate",),
         "argument command: invalid choice: 'frobnicate' (choose from 'demo', 'plant', 'train', 'evaluate', "
         "'export', 'emulate', 'diagnose', 'teacher', 'bench', 'config') (see nestrelay --help)"),
    # checkpoints (policy_<relay>.pt and .json)
    Case("checkpoint", "truncated", ("export", "--policies", "{pol}", "--no-progress"),
         "checkpoint {tmp}/pol/policy_R5.pt: sha256 <hash>... does not match the metadata's <hash>... "
         "(corrupted or replaced weights)",
         _spoil_pt("cut")),
    Case("checkpoint", "truncated, its hash rewritten to match", ("export", "--policies", "{pol}", "--no-progress"),
         "checkpoint {tmp}/pol/policy_R5.pt: cannot load weights (PytorchStreamReader failed reading zip "
         "archive: failed finding central directory)",
         _spoil_pt("cut-rehash")),
    Case("checkpoint", "its .json missing", ("export", "--policies", "{pol}", "--no-progress"),
         "checkpoint {tmp}/pol/policy_R5.json: unreadable metadata (No such file or directory)",
         _spoil_pt("no-json")),
    Case("checkpoint", "its .json not JSON", ("export", "--policies", "{pol}", "--no-progress"),
         "checkpoint {tmp}/pol/policy_R5.json: unreadable metadata (Expecting property name enclosed in double "
         "quotes: line 1 column 2 (char 1))",
         _spoil_pt("bad-json")),
    Case("checkpoint", "another relay's policy under this relay's name",
         ("export", "--policies", "{tmp}/p", "--no-progress"),
         "{tmp}/p/policy_R5.pt: its metadata names relay 'R4', its file name 'R5'",
         _checkpoint(meta={"relay": "R4", "feeder_sha256": "x"})),
    Case("checkpoint", "a relay the feeder does not have", ("export", "--policies", "{tmp}/p", "--no-progress"),
         "{tmp}/p/policy_R9.pt: relay 'R9' is not a relay of the feeder's section (R1, R2, R3, R4, R5)",
         _checkpoint(relay="R9")),
    Case("checkpoint", "the wrong shape", ("export", "--policies", "{tmp}/p", "--no-progress"),
         "{tmp}/p/policy_R5.pt: a network of 20 observations and 11 actions, the plant's relays have 26 and 11",
         _checkpoint(n_obs=20)),
    Case("checkpoint", "trained on another feeder",
         ("evaluate", "--policies", "{tmp}/p", "--no-progress", "--no-int8"),
         "{tmp}/p/policy_R5.pt was trained on another feeder (hash mismatch)",
         _checkpoint(feeder="0" * 64)),
    # exports (manifest.json, the ONNX models, the C table sets, the summaries)
    Case("export", "no manifest.json", EMU,
         "{tmp}/pol/export: an export folder without manifest.json (run nestrelay export again)",
         _export(lambda f: (f / "manifest.json").unlink())),
    Case("export manifest", "not JSON", EMU,
         "{tmp}/pol/export/manifest.json: not JSON (Expecting property name enclosed in double quotes: line 1 "
         "column 2 (char 1))",
         _export(_put("manifest.json", "{"))),
    Case("export manifest", "not a manifest", EMU,
         "{tmp}/pol/export/manifest.json: not an export manifest (an 'artifacts' table of sha256 hashes and "
         "the relays under 'parity')",
         _export(_put("manifest.json", "[1, 2]"))),
    Case("int8 ONNX", "changed (hash mismatch)", EMU,
         "{tmp}/pol/export: artifact policy_R2.int8.onnx: sha256 <hash>... does not match the manifest's "
         "<hash>... (changed since the export)",
         _export(_append("policy_R2.int8.onnx", "x"))),
    Case("int8 ONNX", "not ONNX, the manifest rewritten to match", EMU,
         "{tmp}/pol/export/policy_R2.int8.onnx: corrupt ONNX model <bytes>: Error parsing message with type "
         "'onnx.ModelProto': Wire format was corrupt",
         _export(_put("policy_R2.int8.onnx", "not an onnx model"), rehash=True)),
    Case("float ONNX", "changed (hash mismatch)", EMU,
         "{tmp}/pol/export: artifact policy_R1.onnx: sha256 <hash>... does not match the manifest's <hash>... "
         "(changed since the export)",
         _export(_append("policy_R1.onnx", "x"))),
    Case("C table set", "rfw_tables_R3.c changed", EMU,
         "{tmp}/pol/export: artifact rfw_tables_R3.c: sha256 <hash>... does not match the manifest's <hash>... "
         "(changed since the export)",
         _export(_append("rfw_tables_R3.c", "/* */"))),
    Case("C table set", "rfw_tables_R4.h missing", EMU,
         "export artifact {tmp}/pol/export/rfw_tables_R4.h: cannot read it (No such file or directory)",
         _export(lambda f: (f / "rfw_tables_R4.h").unlink())),
    Case("export summary", "changed (hash mismatch)", ("evaluate", "--policies", "{pol}", "--no-progress"),
         "{tmp}/pol/export: artifact summary_R3.json: sha256 <hash>... does not match the manifest's <hash>... "
         "(changed since the export)",
         _export(_append("summary_R3.json", " "))),
    Case("export summary", "its normalization removed, the manifest rewritten to match", EMU,
         "{tmp}/pol/export/policy_R3.int8.onnx with summary_R3.json: not a table set the firmware takes "
         "(KeyError: 'normalization')",
         _export(_summary("normalization"), rehash=True)),
    Case("export", "tables for another config's supervision level", (*EMU, "--config", "{tmp}/bad.toml"),
         "export: R1's tables hold the supervision level 1.97413 pu, the config's is 2.91828 pu ([agent] "
         "supervision_mult / supervision_mult_relay): export again with it",
         lambda ws: (_with_pol(ws), config("[agent]\nsupervision_mult = 1.7\n")(ws))),
    # key files (emulate --keys)
    Case("key file", "missing", (*EMU, "--keys", "{tmp}/none.toml"),
         "key file not found: {tmp}/none.toml",
         _with_pol),
    Case("key file", "not TOML", KEYS,
         "key file {tmp}/keys.toml is not valid TOML: Invalid initial character for a key part (at line 17, "
         "column 2)",
         _keys(lambda t: t + "[\n")),
    Case("key file", "no [breaker_keys] table", KEYS,
         "key file {tmp}/keys.toml: no [breaker_keys] table",
         _keys(lambda t: t.split("\n[breaker_keys]")[0])),
    Case("key file", "a key not hex", KEYS,
         "key file {tmp}/keys.toml: [keys] R2 is not 32 hex digits",
         _keys(lambda t: t.replace('R2 = "02', 'R2 = "zz', 1))),
    Case("key file", "a key too short", KEYS,
         "key file {tmp}/keys.toml: [keys] R2 is not 32 hex digits",
         _keys(lambda t: t.replace('R2 = "0202', 'R2 = "', 1))),
    Case("key file", "a relay without a key", KEYS,
         "key file {tmp}/keys.toml: [keys] has no key for relay R5",
         _keys(lambda t: t.replace("\nR5 =", "\n#R5 =", 1))),
    Case("key file", "a key for a relay the section lacks", KEYS,
         "key file {tmp}/keys.toml: [keys] R9 is not a relay of this section (R1, R2, R3, R4, R5)",
         _keys(lambda t: t.replace("\n[breaker_keys]", 'R9 = "' + "ab" * 16 + '"\n\n[breaker_keys]'))),
    Case("key file", "two nodes with one key", KEYS,
         "key file {tmp}/keys.toml: [keys] R2 is the same key as [keys] R1 (every node needs its own)",
         _keys(lambda t: t.replace("02" * 16, "01" * 16))),
    Case("key file", "an unknown table", KEYS,
         "key file {tmp}/keys.toml: unknown entry 'extra' (expected [keys] and [breaker_keys])",
         _keys(lambda t: t + "[extra]\nx = 1\n")),
    # candump logs (hil_scripts/capture_replay.py)
    Case("candump log", "missing", ("replay", "{tmp}/none.log", "--bus", "virtual"),
         "candump log {tmp}/none.log: no such file",
         script="capture_replay"),
    Case("candump log", "not a .log file", ("replay", "{tmp}/run.asc", "--bus", "virtual"),
         "candump log {tmp}/run.asc: expected a .log file (candump -L format)",
         lambda ws: ws.write("run.asc", LOG), script="capture_replay"),
    Case("candump log", "a line that is not a frame", ("replay", "{tmp}/run.log", "--bus", "virtual"),
         "candump log {tmp}/run.log, line 2: not a frame '(TIME) CHANNEL ID#DATA' ('(2.0) vcan0 nonsense')",
         lambda ws: ws.write("run.log", LOG + "(2.0) vcan0 nonsense\n"), script="capture_replay"),
    Case("candump log", "bad hex data", ("replay", "{tmp}/run.log", "--bus", "virtual"),
         "candump log {tmp}/run.log, line 2: not a frame '(TIME) CHANNEL ID#DATA' ('(2.0) vcan0 010#0G')",
         lambda ws: ws.write("run.log", LOG + "(2.0) vcan0 010#0G\n"), script="capture_replay"),
    Case("candump log", "binary", ("replay", "{tmp}/run.log", "--bus", "virtual"),
         "candump log {tmp}/run.log: not text (a candump .log is ASCII)",
         lambda ws: ws.write("run.log", bytes(range(256))), script="capture_replay"),
    # the DBC (python -m emulator.can.cgen --dbc; the emulator's codec checks it the same way)
    Case("DBC file", "missing", ("--dbc", "{tmp}/none.dbc", "--out", "{tmp}/gen"),
         "{tmp}/none.dbc: cannot read the DBC (No such file or directory)",
         script="cgen"),
    Case("DBC file", "not a DBC", ("--dbc", "{tmp}/bad.dbc", "--out", "{tmp}/gen"),
         '{tmp}/bad.dbc: not a loadable DBC: DBC: "Invalid syntax at line 1, column 5: "BO_ >>!<<nonsense""',
         lambda ws: ws.write("bad.dbc", "BO_ nonsense\n"), script="cgen"),
    Case("DBC file", "a frame identifier beyond 11 bits", ("--dbc", "{tmp}/bad.dbc", "--out", "{tmp}/gen"),
         '{tmp}/bad.dbc: not a loadable DBC: DBC: "Standard frame id 0x834 is more than 11 bits in message '
         'TRIP_0."',
         _dbc("BO_ 16 TRIP_0:", "BO_ 2100 TRIP_0:"), script="cgen"),
    Case("DBC file", "a trip frame without its MAC", ("--dbc", "{tmp}/bad.dbc", "--out", "{tmp}/gen"),
         "{tmp}/bad.dbc: TRIP_0: signals ['BACKSTOP', 'CMD', 'FV'], expected ['BACKSTOP', 'CMD', 'FV', 'MAC']",
         _dbc(' SG_ MAC : 39|32@0+ (1,0) [0|4294967295] "" BREAKER_0\n', ""), script="cgen"),
    Case("DBC file", "a relay's trip frame missing", ("--dbc", "{tmp}/bad.dbc", "--out", "{tmp}/gen"),
         "{tmp}/bad.dbc: TRIP_9: not a frame name the emulator knows (TRIP_<k>, BRK_STATUS_<k>, HB_<k>, "
         "FAULT_MARKER, MONITOR)",
         _dbc("TRIP_3:", "TRIP_9:"), script="cgen"),
    Case("hil_run --policies", "no export",
         ("--policies", "{tmp}/p", "--bus", "socketcan", "--channel", "vcan0", "--out", "{tmp}/hil"),
         "--policies: no export in {tmp}/p/export (run nestrelay export first)",
         _checkpoint(), script="hil_run"),
    Case("capture --seconds", "negative",
         ("capture", "--out", "{tmp}/c.log", "--bus", "virtual", "--seconds", "-1"),
         "--seconds must be a finite number > 0, got -1.0",
         script="capture_replay"),
    Case("capture --out", "in a missing folder",
         ("capture", "--out", "{tmp}/x/c.log", "--bus", "virtual", "--seconds", "0.1"),
         "--out {tmp}/x/c.log: a .log file in an existing folder",
         script="capture_replay"),
)


def argv(case: Case, ws: Workspace) -> list[str]:
    return [a.format(**ws.places()) for a in case.argv]


def expected_line(case: Case, ws: Workspace) -> str:
    """The whole stderr line the case must print."""
    words = argv(case, ws)
    sub = case.script in WITH_SUBCOMMANDS and words[0] != "frobnicate"
    cmd = f"{case.script} {words[0]}" if sub else case.script
    return f"{cmd}: error: {case.message.format(**ws.places())}"


# placeholders a message may hold for what differs from run to run, and what each stands for
VARIABLE = {"<hash>": "[0-9a-f]{12,16}", "<os error>": "[^()]+"}


def matches(case: Case, ws: Workspace, line: str) -> bool:
    """Whether ``line`` is the case's expected stderr line, a placeholder of VARIABLE standing for
    its text (a file's hash, the operating system's words for an error)."""
    pattern = re.escape(expected_line(case, ws))
    for token, regex in VARIABLE.items():
        pattern = pattern.replace(re.escape(token), regex)
    return re.fullmatch(pattern, line) is not None


def _cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def markdown(cases=CASES) -> str:
    """docs/bad_inputs.md: one row per case, its input, what was wrong, its command and its message."""
    lines = ["# Bad input and the error each gets",
             "",
             "Every input a user gives nestrelay, spoiled one way at a time, and the one line on stderr it",
             "gets (exit status 2, nothing written). Generated by `python -m nestrelay.bad_inputs` from the",
             "cases tests/test_bad_input.py runs; `{tmp}` is the case's folder, `{pol}` a policies folder",
             "with its export, `{repo}` the repository; `<hash>` stands for a file's sha256 (its first hex",
             "digits), `<os error>` for the operating system's words.",
             "",
             "| input | what is wrong | command | message |",
             "|---|---|---|---|"]
    for c in cases:
        cmd = " ".join([PROGRAMS[c.script], *c.argv])
        lines.append(f"| {_cell(c.input)} | {_cell(c.wrong)} | `{_cell(cmd)}` | {_cell(c.message)} |")
    return "\n".join(lines) + "\n"


def main() -> int:
    from export.common import write_atomic

    write_atomic(DOC, markdown())
    print(DOC)
    return 0


if __name__ == "__main__":
    sys.exit(main())
