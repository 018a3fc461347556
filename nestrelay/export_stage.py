"""The export stage: calibration data from the plant, int8 export of every relay, firmware build,
parity figures, and loading the exported int8 policies back as firmware callables.

Calibration and parity observations are recorded from the plant with the trained float policies
acting (so the states the relays really visit, counters included): the training mix plus every
evaluation class of every relay. One part calibrates the quantizer, a disjoint part (at least
``parity_obs`` per relay) measures parity.
"""

from __future__ import annotations

import hashlib
import json
import subprocess
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from export.common import ExportError
from nestrelay.errors import UserError
from nestrelay.pipeline import build_setup_or_fail, load_policies, staged_output, write_atomic, write_json

REPO = Path(__file__).resolve().parent.parent


def record_observations(plant, loaded: dict, episodes: int, seed: int) -> dict[str, np.ndarray]:
    """Observations (n, 26) per relay while the float policies act, over all scenario classes."""
    from emulator.plant.scenarios import EvalClass, Scenarios
    from trainer.evaluate import RLBank
    from trainer.sim import FeederSim

    rng = np.random.default_rng(seed)
    names = plant.section.names
    parts = [plant.sampler.sample(rng, episodes)]
    for relay in names:
        for cls in EvalClass:
            if cls is EvalClass.BACKUP and not plant.section.relays[relay].children:
                continue
            parts.append(plant.sampler.sample(rng, max(2, episodes // 8), cls=cls, relay=relay))
    scen = Scenarios.concat(parts)
    bank = RLBank(plant, {r: (net, norm) for r, (net, norm, _) in loaded.items()})
    sim = FeederSim(plant, plant.episode_steps, np.random.default_rng(seed + 1))
    sim.reset(scen)
    rec = {r: [] for r in names}
    for _ in range(plant.episode_steps):
        live = ~sim.counter.tripped.reshape(sim.B, sim.R)
        for i, r in enumerate(names):
            rec[r].append(sim.obs[live[:, i], i])
        acts, _ = bank.decide(sim)
        sim.step(acts)
    return {r: np.concatenate(v).astype(np.float32) for r, v in rec.items()}


def export_untrained(config, plant, folder: Path) -> Path:
    """Untrained networks (seeded by relay position) for every relay of ``plant``, saved in ``folder``
    and exported there as ``run_export`` exports trained ones (``folder/export``). Under the config's
    section 4a rules their counters and step backstops trip, and the firmware's cost does not depend on
    the weights: enough for the emulator's tests and benchmark."""
    import torch

    from trainer.networks import ObsNormalizer, QNetwork, save_checkpoint

    for i, r in enumerate(plant.section.names):
        torch.manual_seed(i)
        save_checkpoint(folder / f"policy_{r}", QNetwork(), ObsNormalizer.identity(plant.agent.n_obs),
                        {"relay": r, "feeder_sha256": plant.feeder_hash})
    run_export(config, folder, folder / "export", progress=False, parity_obs=200)
    return folder


def build_firmware() -> str:
    """Build the static library with the strict flags; returns its path."""
    try:
        subprocess.run(["make", "-s", "-C", str(REPO / "firmware")], check=True, capture_output=True, text=True)
    except subprocess.CalledProcessError as exc:
        msg = (exc.stderr or exc.stdout or "").strip().splitlines()
        raise UserError(f"firmware build failed: {msg[-1] if msg else exc}") from None
    return str(REPO / "firmware" / "build" / "librfw.a")


def relay_rules(plant, relay: str):
    """The section 4a rules (docs/relay_agent.md) the plant applies at ``relay``, as its tables hold them
    (``export.ctables.RelayRules``): the export writes them, ``check_relay_rules`` compares them."""
    from export.ctables import RelayRules

    i, c, a, spc = plant.section.names.index(relay), plant.calibration, plant.agent, plant.samples_per_cycle
    return RelayRules(sup_pu=c.sup_pu[i], il_pu=c.il_pu[i], il_rel=a.reset_interlock_rel,
                      il_rise=a.reset_interlock_rise, il_k=a.il_k(spc), il_v_hold=a.reset_interlock_v_hold_pu,
                      il_v_rise=a.reset_interlock_v_rise_pu, bs_pu=c.bs_pu[i], bs_rise=a.backstop_rise,
                      bs_drop=a.backstop_drop, bs_k=a.bs_k(spc), bs_delay=int(c.bs_delay_steps[i]),
                      dr_rel=c.dr_rel[i], mc_on=int(c.mc_on[i]))


# what each rule is and the [agent] config keys that set it, for check_relay_rules's error line
_RULES_SAID = {"sup_pu": ("supervision level", " pu", "supervision_mult / supervision_mult_relay"),
               "il_pu": ("reset interlock level", " pu", "reset_interlock_mult"),
               "il_rel": ("reset interlock ratio", "", "reset_interlock_rel"),
               "il_rise": ("reset interlock rise", "", "reset_interlock_rise"),
               "il_k": ("reset interlock reference step", "", "reset_interlock_memory_cycles"),
               "il_v_hold": ("reset interlock voltage hold", " pu", "reset_interlock_v_hold_pu"),
               "il_v_rise": ("reset interlock voltage recovery", " pu", "reset_interlock_v_rise_pu"),
               "bs_pu": ("step backstop level", " pu", "backstop_level_mult / backstop_relays"),
               "bs_rise": ("step backstop rise", "", "backstop_rise"),
               "bs_drop": ("step backstop drop-out rise", "", "backstop_drop"),
               "bs_k": ("step backstop reference step", "", "backstop_memory_cycles"),
               "bs_delay": ("step backstop delay", " samples", "backstop_delay_cycles / backstop_grade_cycles"),
               "dr_rel": ("decline reset ratio", "", "decline_reset_rel / decline_reset_relays"),
               "mc_on": ("monotone countdown flag (1: on)", "", "monotone_countdown_relays")}


def _tables_from_qdq(qdq: bytes, summary: dict):
    from export.ctables import RelayRules, tables_fields
    from export.quantize import qdq_to_params
    from firmware.rfw import Tables

    params = qdq_to_params(qdq)
    norm = summary["normalization"]
    fields = tables_fields(params, np.array(norm["mean"], np.float32), np.array(norm["inv_std"], np.float32),
                           np.array(summary["k_ch"], np.float64), summary["samples_per_cycle"], summary["tick"],
                           obs_clip=float(norm["clip"]), rules=RelayRules.from_mapping(summary))
    return Tables.from_arrays(fields), params


def c_parity(tables, params, qdq: bytes, parity_raw: np.ndarray, normalizer) -> dict:
    """C firmware policy vs the numpy integer reference and vs ORT's QDQ model: the float32 Q-values
    bit for bit (docs/relay_agent.md section 3b), and the actions."""
    from export.onnx_export import run_onnx
    from export.reference import greedy_actions, reference_q
    from firmware.rfw import policy

    q_c, a_c = policy(tables, parity_raw)
    xn = normalizer.apply(parity_raw)
    ref_q = reference_q(xn, params)
    ort = run_onnx(qdq, xn)
    bits_c = q_c.view(np.uint32)
    return {"n": int(len(parity_raw)),
            "c_equals_reference": bool(np.array_equal(bits_c, ref_q.view(np.uint32))),
            "c_equals_reference_outputs": int((bits_c == ref_q.view(np.uint32)).sum()),
            "c_equals_ort": bool(np.array_equal(bits_c, ort.view(np.uint32))),
            "c_equals_ort_outputs": int((bits_c == ort.view(np.uint32)).sum()),
            "outputs": int(q_c.size),
            "c_actions_equal_reference": bool(np.array_equal(a_c, greedy_actions(ref_q))),
            "c_actions_equal_ort": bool(np.array_equal(a_c, greedy_actions(ort)))}


def run_export(config, policies_dir: Path, out: Path, progress: bool = True, parity_obs: int = 10000) -> dict:
    """Export every relay's policy to ``out``; returns the report's ``export`` section."""
    import torch

    from export.pipeline import build_export_manifest, export_policy

    torch.set_num_threads(1)
    plant = build_setup_or_fail(config)
    loaded = load_policies(policies_dir, plant)
    seed = int(config.data["nested"]["seed"])
    episodes = 48
    obs = record_observations(plant, loaded, episodes, seed + 500)
    while min(len(v) for v in obs.values()) < parity_obs + 2000:
        episodes *= 2
        obs = record_observations(plant, loaded, episodes, seed + 500)
    build_firmware()
    rng = np.random.default_rng(seed + 501)
    exports, section = {}, {}
    for relay, (net, norm, _meta) in sorted(loaded.items()):
        o = obs[relay][rng.permutation(len(obs[relay]))]
        calib, par = o[: len(o) - parity_obs], o[len(o) - parity_obs:]
        calib = calib[: 20000]
        cal = plant.relay_calibration(relay)
        pt_hash = hashlib.sha256((Path(policies_dir) / f"policy_{relay}.pt").read_bytes()).hexdigest()
        prov = f"nestrelay export of policy_{relay}.pt sha256 {pt_hash[:16]}, feeder {plant.feeder_hash[:16]}"
        try:
            arts = export_policy(relay, net, norm, calib, np.array(cal["k_ch"]), plant.samples_per_cycle,
                                 plant.agent.tick, prov, parity_obs_raw=par, rules=relay_rules(plant, relay))
        except ExportError as exc:  # already one clear line
            raise UserError(str(exc)) from None
        except Exception as exc:  # onnx/onnxruntime failures: one line naming the relay
            raise UserError(f"export of {relay} failed: {str(exc).splitlines()[0]}") from None
        summary = json.loads(arts[f"summary_{relay}.json"])
        tables, params = _tables_from_qdq(arts[f"policy_{relay}.int8.onnx"], summary)
        cp = c_parity(tables, params, arts[f"policy_{relay}.int8.onnx"], par, norm)
        summary["c_parity"] = cp
        arts[f"summary_{relay}.json"] = (json.dumps(summary, indent=2, sort_keys=True) + "\n").encode()
        exports[relay] = arts
        # C == reference / ORT: every float32 Q-value bit for bit and every action
        section[relay] = {"qat": summary["qat"],   # quantization-aware network: trained hidden scales
                          "c_equals_reference": cp["c_equals_reference"] and cp["c_actions_equal_reference"],
                          "c_equals_ort": cp["c_equals_ort"] and cp["c_actions_equal_ort"],
                          "int8_float_action_agreement": round(summary["parity"]["int8_float_action_agreement"], 6),
                          "int8_float_operation_agreement":
                              round(summary["parity"]["int8_float_operation_agreement"], 6),
                          "parity_observations": cp["n"], "calibration_observations": int(len(calib)),
                          "reference_equals_ort": summary["parity"]["reference_eq_ort_rows"] == cp["n"]}
    manifest = build_export_manifest(exports, plant.observation_spec)
    result = {"relays": section, "folder": str(out), "firmware_library": "firmware/build/librfw.a"}
    with staged_output(out) as tmp:
        for arts in exports.values():
            for name, data in arts.items():
                write_atomic(tmp / name, data)
        write_atomic(tmp / "manifest.json", manifest)
        write_json(tmp / "export.json", result)
    return result


@dataclass(frozen=True)
class FirmwarePolicy:
    """One relay's exported table set run by the C firmware's policy: obs (n, 26) float32 -> actions
    (n,). Its tables hold the relay's section 4a rules (docs/relay_agent.md; ``relay_rules``), which
    the simulator applies from the plant (``check_relay_rules`` compares them)."""

    tables: object   # firmware.rfw.Tables

    def __call__(self, obs):
        from firmware.rfw import policy

        return policy(self.tables, obs)[1]

    @property
    def sup_pu(self) -> np.float32:
        return np.float32(self.tables["sup_pu"])



def check_relay_rules(plant, policies: Mapping[str, FirmwarePolicy]) -> None:
    """UserError unless every firmware policy's tables hold the plant's supervision level, reset
    interlock, step backstop and decline reset: the evaluation applies the plant's (``FeederSim.step``), a
    relay the ones in its tables."""
    for relay, p in policies.items():
        want = relay_rules(plant, relay)
        for field, (what, unit, key) in _RULES_SAID.items():
            got = p.tables[field][()]   # the field's C type: float32, the delay uint32
            if got != getattr(want, field):
                raise UserError(f"export: {relay}'s tables hold the {what} {float(got):.6g}{unit}, the config's "
                                f"is {float(getattr(want, field)):.6g}{unit} ([agent] {key}): export again with it")


def firmware_bank(plant, policies: Mapping[str, FirmwarePolicy]):
    """The evaluation's bank (``trainer.evaluate.CallableBank``) of the firmware policies, once their
    tables are shown to hold the plant's supervision level (``check_relay_rules``)."""
    from trainer.evaluate import CallableBank

    check_relay_rules(plant, policies)
    return CallableBank(plant, policies)


def _export_manifest(folder: Path) -> dict:
    """The export's manifest.json, checked to be one: its artifacts each with a sha256, its relays."""
    path = folder / "manifest.json"
    try:
        doc = json.loads(path.read_bytes())
    except OSError as exc:
        raise UserError(f"cannot read {path}: {exc.strerror}") from None
    except ValueError as exc:
        raise UserError(f"{path}: not JSON ({str(exc).splitlines()[0]})") from None
    arts = doc.get("artifacts") if isinstance(doc, dict) else None
    if not isinstance(arts, dict) or not isinstance(doc.get("parity"), dict) or not doc["parity"] or not all(
            isinstance(e, dict) and isinstance(e.get("sha256"), str) for e in arts.values()):
        raise UserError(f"{path}: not an export manifest (an 'artifacts' table of sha256 hashes and the "
                        "relays under 'parity')")
    return doc


def load_firmware_policies(folder: Path) -> dict[str, FirmwarePolicy]:
    """``{relay: FirmwarePolicy}`` running the exported int8 tables in the C firmware. Every artifact of
    the manifest (the ONNX models and C table sets too: the export is used whole or not at all) is
    checked against its sha256 first, and each relay's table version against the firmware's."""
    from export.manifest import verify_artifact
    from firmware.layout import TABLES_VERSION

    folder = Path(folder)
    manifest = _export_manifest(folder)
    data = {}
    for name in sorted(manifest["artifacts"]):
        path = folder / name
        if Path(name).name != name:
            raise UserError(f"{folder / 'manifest.json'}: artifact name {name!r} is not a file name")
        try:
            data[name] = path.read_bytes()
        except OSError as exc:
            raise UserError(f"export artifact {path}: cannot read it ({exc.strerror})") from None
        try:
            verify_artifact(manifest, name, data[name])
        except ExportError as exc:        # the hash differs
            raise UserError(f"{folder}: {exc} (changed since the export)") from None
    out = {}
    for relay in sorted(manifest["parity"]):
        if not relay.isascii() or not relay.isalnum():   # it names files: no separators, no controls
            raise UserError(f"{folder / 'manifest.json'}: parity entry {relay!r} is not a relay name")
        qdq_name, summ_name = f"policy_{relay}.int8.onnx", f"summary_{relay}.json"
        for name in (qdq_name, summ_name):
            if name not in data:
                raise UserError(f"{folder / 'manifest.json'}: no artifact {name} for relay {relay}")
        try:
            summary = json.loads(data[summ_name])
        except ValueError as exc:
            raise UserError(f"{folder / summ_name}: not JSON ({str(exc).splitlines()[0]})") from None
        version = summary.get("tables_version") if isinstance(summary, dict) else None
        if version != TABLES_VERSION:
            raise UserError(f"{folder}: {relay}'s export has table version {version or '3 or older'}, the "
                            f"firmware's is {TABLES_VERSION} (the supervision level, its reset interlock, the "
                            "step backstop and the decline reset, docs/relay_agent.md section 4a): run nestrelay "
                            "export again")
        try:
            tables = _tables_from_qdq(data[qdq_name], summary)[0]
        except (UserError, ExportError) as exc:
            raise UserError(f"{folder / qdq_name}: {exc}") from None
        except Exception as exc:  # noqa: BLE001 - onnx, numpy and the table builder: a bad model or summary
            raise UserError(f"{folder / qdq_name} with {summ_name}: not a table set the firmware takes "
                            f"({type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''})") from None
        out[relay] = FirmwarePolicy(tables)
    return out
