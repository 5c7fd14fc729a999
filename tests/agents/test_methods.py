"""agents.train.methods: the registry is what fine-tuning configs choose from, each method's settings dataclass is
its config section (defaults, normalisation, unknown keys refused), each checks its own length keys, and the online
schedule spreads a budget over whole iterations."""
import pytest

from agents.train.finetune import LOSS_TERMS, METHODS, FinetuneConfig
from agents.train.methods import BUILTIN_METHODS, FINETUNE_METHODS, DPOSettings, PPOSettings, RWRSettings
from agents.train.methods.finetuning import settings_section
from agents.train.methods.online import online_schedule


def test_registry_is_the_config_choice():
    assert METHODS == ("dpo", "rwr", "ppo") == BUILTIN_METHODS == tuple(FINETUNE_METHODS)[:3]
    assert LOSS_TERMS == {"dpo": ("dpo", "fm", "kin"), "rwr": ("rwr", "fm", "kin"), "ppo": ("objective", "kl", "fm", "kin")}
    defaults = FinetuneConfig()
    for name in METHODS:
        method = FINETUNE_METHODS[name]
        assert getattr(defaults, name) == settings_section(name, None, method.Settings).__dict__, name
    with pytest.raises(ValueError, match="config key 'method': must be one of .* got 'grpo' .*plugins"):
        FinetuneConfig(method="grpo")


def test_settings_sections_normalise_and_refuse():
    assert settings_section("dpo", {"beta": 20}, DPOSettings) == DPOSettings(beta=20.0, num_mc=4)
    assert isinstance(settings_section("dpo", {"beta": "1e2"}, DPOSettings).beta, float)
    assert settings_section("ppo", {"sigma": [0.1, 0]}, PPOSettings).sigma == [0.1, 0.0]
    assert FinetuneConfig(rwr={"beta": 3}).rwr == {**RWRSettings().__dict__, "beta": 3.0}
    for key, section, match in (("dpo", {"temperature": 1}, "config key 'dpo': unknown keys \\['temperature'\\]"),
                                ("dpo", {"num_mc": 0}, "'dpo.num_mc'"), ("rwr", {"normalize_weights": 1}, "'rwr."),
                                ("ppo", {"sigma": 1.5}, "'ppo.sigma'"), ("ppo", {"log_prob_reduction": "max"}, "'ppo."),
                                ("ppo", [0.1], "'ppo'")):
        with pytest.raises(ValueError, match=match):
            FinetuneConfig(method="dpo", **{key: section})


def test_each_method_checks_its_length_keys():
    FINETUNE_METHODS["dpo"].check_config(FinetuneConfig(method="dpo", epochs=None, max_steps=3))
    with pytest.raises(ValueError, match="exactly one of epochs / max_steps"):
        FinetuneConfig(method="dpo", epochs=2, max_steps=3)
    assert FinetuneConfig(method="ppo", iterations=None, budget={"reward_evals": 8, "grad_steps": 2}).iterations is None
    with pytest.raises(ValueError, match="ppo needs iterations"):
        FinetuneConfig(method="ppo")


def test_online_schedule():
    cfg = FinetuneConfig(method="rwr", iterations=5, updates_per_iteration=3, batch_size=2, group_size=4)
    assert online_schedule(cfg) == (5, 15)
    cfg = FinetuneConfig(method="rwr", batch_size=2, group_size=4, budget={"reward_evals": 24, "grad_steps": 7})
    assert online_schedule(cfg) == (3, 7)
    with pytest.raises(ValueError, match="not a multiple"):
        online_schedule(FinetuneConfig(method="rwr", batch_size=2, group_size=4,
                                       budget={"reward_evals": 20, "grad_steps": 7}))
