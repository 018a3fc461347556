import pytest


@pytest.fixture(scope="session")
def quick_plant():
    """The plant of configs/quick.toml (IEEE 34 section), built once per test session."""
    from nestrelay.config import load_config
    from trainer.setup import build_setup

    return build_setup(load_config())


@pytest.fixture(scope="session")
def untrained_r5(quick_plant, tmp_path_factory):
    """An R5 network that always holds (action 0: it never arms; the other relays hold too): it fails
    where its teacher clears. (A random network is no longer sure to fail: one that keeps choosing
    "set k" is, under the supervision and the monotone countdown, a definite-time relay.)"""
    import torch

    from trainer.networks import ObsNormalizer, QNetwork, save_checkpoint

    folder = tmp_path_factory.mktemp("pol")
    torch.manual_seed(0)
    net = QNetwork()
    last = [m for m in net.modules() if isinstance(m, torch.nn.Linear)][-1]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.zero_()
        last.bias[0] = 1.0
    save_checkpoint(folder / "policy_R5", net, ObsNormalizer.identity(26),
                    {"relay": "R5", "feeder_sha256": quick_plant.feeder_hash})
    return folder


@pytest.fixture(scope="session")
def random_export(quick_plant, tmp_path_factory):
    """Untrained networks for every relay, exported as the pipeline exports them (int8 tables for the
    firmware): under the config's section 4a rules their counters and step backstops trip, which is all
    a bus test needs. The folder holds the policies and ``export/``."""
    from nestrelay.config import load_config
    from nestrelay.export_stage import export_untrained

    return export_untrained(load_config(), quick_plant, tmp_path_factory.mktemp("random_policies"))
