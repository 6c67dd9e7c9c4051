import logging

import pytest
import torch

from driveworld.models import prompt as prompt_module
from driveworld.models.prompt import TASK_PROMPTS, TaskPrompt, encode_sentences


@pytest.fixture(scope="session")
def text_embeddings() -> torch.Tensor:
    """The real text encoder, run once per test session (the module cache serves every later call)."""
    return encode_sentences(list(TASK_PROMPTS.values()))


def test_prompt_sentences_include_the_papers():
    assert TASK_PROMPTS["detection"] == "The task is for 3D object detection of the current scene."
    assert TASK_PROMPTS["planning"] == ("The task involves planning with consideration for both the current "
                                        "and future scenes.")
    assert {"occupancy_current", "occupancy_future", "tracking", "mapping", "motion_forecasting",
            "occupancy_prediction"} <= set(TASK_PROMPTS)


def test_text_embeddings_are_cached_and_carried_by_the_state_dict(text_embeddings):
    assert text_embeddings.shape == (len(TASK_PROMPTS), 384)
    torch.testing.assert_close(text_embeddings.norm(dim=1), torch.ones(len(TASK_PROMPTS)))
    loads = prompt_module._text_model.cache_info().misses
    prompt = TaskPrompt(out_channels=6, bev_hw=(10, 10), channels=8, num_upsamples=2)
    maps = prompt(["detection", "planning", "detection"])
    assert maps.shape == (3, 6, 10, 10)
    assert torch.equal(maps[0], maps[2]) and not torch.equal(maps[0], maps[1])
    assert prompt_module._text_model.cache_info().misses == loads
    assert not any(p is prompt.embeddings for p in prompt.parameters())
    state = prompt.state_dict()
    torch.testing.assert_close(state["embeddings"], text_embeddings)
    fresh = TaskPrompt(out_channels=6, bev_hw=(10, 10), channels=8, num_upsamples=2)
    fresh.load_state_dict(state)
    assert bool(fresh.embeddings_ready)
    torch.testing.assert_close(fresh(["planning"]), maps[1:2])
    with pytest.raises(KeyError):
        prompt(["dancing"])


def test_learned_embeddings_when_the_text_encoder_is_missing(monkeypatch, caplog):
    monkeypatch.setattr(prompt_module, "text_encoder_available", lambda: False)
    with caplog.at_level(logging.WARNING, logger=prompt_module.__name__):
        prompt = TaskPrompt(out_channels=4, bev_hw=(8, 8), channels=8, num_upsamples=2)
    assert "learned" in caplog.text
    assert isinstance(prompt.embeddings, torch.nn.Parameter)
    prompt(["mapping"]).sum().backward()
    assert prompt.embeddings.grad[list(TASK_PROMPTS).index("mapping")].abs().sum() > 0
