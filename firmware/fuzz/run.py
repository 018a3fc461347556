"""Build, seed and run the firmware's libFuzzer targets (firmware/fuzz/README.md).

    .venv/bin/python -m firmware.fuzz.run --runs 1000000      # what `make fuzz` runs

Each target (fuzz_unpack, fuzz_init, fuzz_step: ASan and UBSan) first replays its regression inputs
(firmware/fuzz/regressions/<target>/, every crashing input found so far), then runs for the given
number of executions from its seeds: real table sets of an export (an untrained one of the default
config unless ``--export`` names one) for fuzz_init and fuzz_step, which also steps them. A crash, a
sanitizer report or a broken invariant stops the run with the input's path. The summary gives each
target's executions and libFuzzer's coverage: ``cov`` (instrumented edges reached) and ``ft``
(features: edges with hit counts); libFuzzer's own lines go to firmware/build/fuzz/fuzz_<target>.log
as it runs.
"""

from __future__ import annotations

import argparse
import math
import os
import re
import shutil
import struct
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from nestrelay.errors import UserError

FUZZ_DIR = Path(__file__).resolve().parent
BUILD = FUZZ_DIR.parent / "build" / "fuzz"
REGRESSIONS = FUZZ_DIR / "regressions"
TARGETS = ("unpack", "init", "step")
TABLES_ENV = "RFW_FUZZ_TABLES"   # fuzz_step reads its table sets from the file this names
FUZZ_CC = "clang-14"             # Debian's clang-14 and libclang-rt-14-dev (libFuzzer, the sanitizers)
SEED = 1                         # libFuzzer's -seed: a run is repeatable for the same binary and corpus
# fuzz_init's inputs are whole table sets, mutated in place: libFuzzer's length control (which grows
# inputs from a few bytes) would cut them to a prefix
TARGET_FLAGS = {"unpack": (), "init": ("-len_control=0",), "step": ()}
_DONE = re.compile(r"^#(\d+)\s+DONE\s+cov: (\d+) ft: (\d+) corp: (\d+)/", re.M)

# the input layouts of fuzz_init.c and fuzz_step.c, for the seeds
N_CH = 6
INIT_STEPS = 8               # fuzz_init.c FUZZ_MAX_STEPS
CODE_PER_AMP = 128.0         # fuzz_step.c FUZZ_CODE_PER_AMP: ADC code amplitude per amplitude-byte unit
SYNTH_MAX_LEN = 32           # fuzz_step.c FUZZ_SYNTH_MAX_LEN
STEP_BIT = 0x80              # fuzz_step.c FUZZ_STEP_BIT
Q14 = 16384                  # the DFT coefficients' scale (firmware/src/rfw_coeffs.c)
LAG_256 = 21                 # the seeds' current lag, 1/256 of a cycle (about 30 degrees)
SEED_PU = (1.0, 3.0, 10.0)   # the seeds' pre-fault, fault and heavy-fault phase currents (pu)


class FuzzError(RuntimeError):
    """A target failed: its build, a regression input, or an input found by this run."""


@dataclass(frozen=True)
class FuzzResult:
    target: str
    runs: int
    cov: int          # libFuzzer's cov: instrumented edges reached
    ft: int           # libFuzzer's ft: features (edges with hit-count buckets)
    corpus: int       # inputs in the corpus at the end
    wall_s: float

    def line(self) -> str:
        rate = self.runs / self.wall_s if self.wall_s > 0 else math.inf
        return (f"fuzz_{self.target}: {self.runs} runs clean, cov {self.cov}, ft {self.ft}, corpus {self.corpus}, "
                f"{self.wall_s:.0f} s ({rate:.0f} exec/s)")


def missing_toolchain() -> str | None:
    """Why the targets cannot be built here (None if they can): clang-14 with libFuzzer."""
    if shutil.which(FUZZ_CC) is None:
        return f"{FUZZ_CC} not found (Debian packages clang-14 libclang-rt-14-dev: make fuzz-setup)"
    probe = subprocess.run([FUZZ_CC, "-print-file-name=libclang_rt.fuzzer-x86_64.a"], capture_output=True, text=True)
    lib = probe.stdout.strip()
    if probe.returncode != 0 or not Path(lib).is_absolute() or not Path(lib).exists():
        return f"{FUZZ_CC} has no libFuzzer runtime (Debian package libclang-rt-14-dev: make fuzz-setup)"
    return None


def build() -> None:
    """make -C firmware/fuzz: the three targets in firmware/build/fuzz."""
    done = subprocess.run(["make", "-s", "-C", str(FUZZ_DIR), f"FUZZ_CC={FUZZ_CC}"], capture_output=True, text=True)
    if done.returncode != 0:
        lines = (done.stderr or done.stdout).strip().splitlines()
        raise FuzzError(f"fuzz build failed: {lines[-1] if lines else done.returncode}")


def table_sets(export_dir: Path) -> list:
    """The export's table sets (``firmware.rfw.Tables``) in relay order, checked against its manifest."""
    from nestrelay.export_stage import load_firmware_policies

    policies = load_firmware_policies(export_dir)
    return [policies[r].tables for r in sorted(policies)]


def tables_bytes(tables) -> bytes:
    """One table set as the bytes of its rfw_tables_t (this machine's layout: what the targets read)."""
    from firmware.rfw import ffi

    return bytes(ffi.buffer(tables.to_cdata()))


def _amp_byte(tables, pu: float) -> int:
    """The amplitude byte whose cosine (fuzz_step.c fuzz_wave) has ``pu`` on the relay's most sensitive
    phase current (a lateral's relay has one phase: the other k_ch are 0)."""
    n, k = int(tables["samples_per_cycle"]), float(max(tables["k_ch"][:3]))
    code = pu / (k * n / 2 * Q14)  # DFT magnitude of amplitude A: A * N / 2 * 2^14
    return max(1, min(255, round(code / CODE_PER_AMP)))


def seeds(sets: list) -> dict[str, dict[str, bytes]]:
    """``{target: {name: input}}``: starting inputs for each target (the targets' layouts in their .c)."""
    import cantools

    from emulator.can.codec import DBC_PATH

    n_messages = len(cantools.database.load_file(DBC_PATH, strict=True).messages)
    out: dict[str, dict[str, bytes]] = {t: {} for t in TARGETS}
    for i in range(n_messages):
        out["unpack"][f"message{i:02d}"] = bytes([i]) + bytes(range(0x5A, 0x62))
    n = int(sets[0]["samples_per_cycle"])
    for r, t in enumerate(sets):
        a = CODE_PER_AMP * _amp_byte(t, SEED_PU[1])
        tail = b"".join(bytes([1]) + struct.pack(f"<{N_CH}h", *(round(a * math.cos(2 * math.pi * (j / n - c % 3 / 3)))
                                                                  for c in range(N_CH)))
                        for j in range(INIT_STEPS))
        out["init"][f"tables{r}"] = tables_bytes(t) + tail

    def header(mode: int, relays: int, n0: int, t) -> bytes:
        return bytes([mode, relays]) + struct.pack("<q", n0) + bytes([_amp_byte(t, SEED_PU[0])] * N_CH)

    def synth(head: int, length: int, pu: float, t) -> bytes:
        return (bytes([head, length - 1]) + bytes([_amp_byte(t, pu)] * 3 + [_amp_byte(t, SEED_PU[0])] * 3)
                + bytes([LAG_256]))

    # a fault on each relay alone (rfw_run, then rfw_step), on all at once, a heavy one, raw codes
    for r, t in enumerate(sets):
        for name, mode in (("run", 0), ("step", STEP_BIT)):
            out["step"][f"fault_{name}_{r}"] = (header(0, 1 << r, 0, t) + synth(mode | 1, n, SEED_PU[0], t)
                                                + synth(mode | 1, SYNTH_MAX_LEN, SEED_PU[1], t))
    everyone = (1 << len(sets)) - 1
    out["step"]["fault_all"] = (header(0, everyone, 0, sets[0]) + synth(everyone, n, SEED_PU[0], sets[0])
                                + synth(everyone, SYNTH_MAX_LEN, SEED_PU[1], sets[0]))
    out["step"]["heavy"] = header(0, 1, -5 * n, sets[0]) + synth(1, SYNTH_MAX_LEN, SEED_PU[2], sets[0])
    out["step"]["raw"] = header(1, 1, 7, sets[0]) + bytes([1, 3]) + bytes(range(48))
    return out


def untrained_export(folder: Path) -> Path:
    """An export of untrained networks for the default config's relays (``export_untrained``: seeded,
    so the same tables every time), made once in ``folder``; returns its export folder."""
    from nestrelay.config import load_config
    from nestrelay.export_stage import export_untrained
    from trainer.setup import build_setup

    export = folder / "export"
    if not (export / "manifest.json").exists():
        shutil.rmtree(folder, ignore_errors=True)
        folder.mkdir(parents=True)
        config = load_config()
        export_untrained(config, build_setup(config), folder)
    return export


def write_inputs(sets: list, work: Path) -> dict[str, str]:
    """Write the tables file and the seeds under ``work``; the environment the targets need."""
    tables_file = work / "tables.bin"
    tmp = tables_file.with_suffix(".tmp")
    tmp.write_bytes(b"".join(tables_bytes(t) for t in sets))
    tmp.replace(tables_file)
    for target, inputs in seeds(sets).items():
        folder = work / "seeds" / target
        shutil.rmtree(folder, ignore_errors=True)
        folder.mkdir(parents=True)
        for name, data in inputs.items():
            (folder / name).write_bytes(data)
    return {TABLES_ENV: str(tables_file)}


def _run(target: str, args: list[str], env: dict[str, str]) -> subprocess.CompletedProcess:
    return subprocess.run([str(BUILD / f"fuzz_{target}"), *args], capture_output=True, text=True,
                          env={**os.environ, **env})


def _tail(text: str, n: int = 12) -> str:
    return "\n".join(text.strip().splitlines()[-n:])


def replay(target: str, env: dict[str, str]) -> int:
    """Run every regression input of ``target`` once; returns how many. FuzzError if one fails."""
    inputs = sorted(p for p in (REGRESSIONS / target).glob("*") if p.is_file() and p.name != "README.md")
    if inputs:
        done = _run(target, [str(p) for p in inputs], env)
        if done.returncode != 0:
            raise FuzzError(f"fuzz_{target}: a regression input fails again:\n{_tail(done.stderr)}")
    return len(inputs)


def fuzz(target: str, runs: int, work: Path, env: dict[str, str]) -> FuzzResult:
    """``runs`` executions of ``target`` from a fresh corpus and its seeds; FuzzError on a crash."""
    corpus = work / "corpus" / target
    shutil.rmtree(corpus, ignore_errors=True)
    corpus.mkdir(parents=True)
    crashes = work / "crashes"
    crashes.mkdir(exist_ok=True)
    log = work / f"fuzz_{target}.log"   # libFuzzer's progress lines, as they come (tail -f)
    t0 = time.monotonic()
    with log.open("w") as f:
        done = subprocess.run([str(BUILD / f"fuzz_{target}"), f"-runs={runs}", f"-seed={SEED}",
                               f"-artifact_prefix={crashes}/{target}-", *TARGET_FLAGS[target], str(corpus),
                               str(work / "seeds" / target)], stdout=f, stderr=subprocess.STDOUT,
                              env={**os.environ, **env})
    wall_s = time.monotonic() - t0
    text = log.read_text(errors="replace")
    final = _DONE.findall(text)
    if done.returncode != 0 or not final:
        raise FuzzError(f"fuzz_{target} failed (exit {done.returncode}); the input is in {crashes} "
                        f"(keep it in {REGRESSIONS / target}):\n{_tail(text)}")
    n, cov, ft, corp = (int(x) for x in final[-1])
    return FuzzResult(target, n, cov, ft, corp, wall_s)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m firmware.fuzz.run", description=__doc__.split("\n\n")[0])
    p.add_argument("--runs", type=int, default=1_000_000, help="executions per target (default 1000000)")
    p.add_argument("--export", type=Path, help="an export folder whose table sets seed fuzz_init and fuzz_step "
                   "(default: an untrained export of the default config, made once in firmware/build/fuzz)")
    p.add_argument("--target", choices=TARGETS, action="append", help="only these targets (repeatable)")
    a = p.parse_args(argv)
    if a.runs < 1:
        p.error(f"--runs {a.runs}: must be at least 1")
    why = missing_toolchain()
    if why:
        print(f"fuzz: {why}", file=sys.stderr)
        return 2
    try:
        build()
        export = a.export if a.export is not None else untrained_export(BUILD / "untrained")
        env = write_inputs(table_sets(export), BUILD)
        for target in a.target or TARGETS:
            n = replay(target, env)
            print(f"fuzz_{target}: {n} regression inputs replayed clean", flush=True)
            print(fuzz(target, a.runs, BUILD, env).line(), flush=True)
    except UserError as exc:
        print(f"fuzz: {exc}", file=sys.stderr)
        return 2
    except FuzzError as exc:
        print(f"fuzz: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
