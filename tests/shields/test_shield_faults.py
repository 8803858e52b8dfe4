"""Fault-injection matrix over the MPS shield: every injected fault must make it fail closed.

Each fault is injected into one control step (values, dtypes, layouts, keys, batch changes, nominal and
world-model exceptions, out-of-range observations and actions). Fail closed means: the returned action is
the fallback (``zero``: all zeros in env units), the decision says it intervened, and its reason names the
actual fault (a substring per fault kind). The matrix prints ``handled / total``.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from test_shield import IMG, env_obs, make_shield, parts, to_batch  # noqa: F401  (the shared fixture)


def _set(key, fn):
    def inject(shield, batch):
        batch[key] = fn(batch[key])
        return batch
    return inject


def _drop(key):
    def inject(shield, batch):
        del batch[key]
        return batch
    return inject


def _patch(attr_path, fn):
    """Replace ``shield.<attr_path>`` by ``fn`` for this step."""
    def inject(shield, batch):
        *owner, name = attr_path.split(".")
        obj = shield
        for part in owner:
            obj = getattr(obj, part)
        setattr(obj, name, fn)
        return batch
    return inject


def _raise(msg):
    def boom(*a, **k):
        raise RuntimeError(msg)
    return boom


RGB, IR, STATE = "observation.images.rgb", "observation.images.ir", "observation.state"

# fault kind -> (injection, substring the reason must contain)
FAULTS = {
    # values
    "nan_state": (_set(STATE, lambda x: x.index_fill(1, torch.tensor([1]), float("nan"))), "non-finite"),
    "inf_image": (_set(RGB, lambda x: x.index_fill(2, torch.tensor([0]), float("inf"))), "non-finite"),
    "neg_inf_ir": (_set(IR, lambda x: x.index_fill(3, torch.tensor([2]), float("-inf"))), "non-finite"),
    "huge_state": (_set(STATE, lambda x: x + 1e6), "outside the range"),
    "image_above_one": (_set(RGB, lambda x: x * 0 + 5.0), "outside the range"),
    "negative_image": (_set(IR, lambda x: x * 0 - 1.0), "outside the range"),
    "state_just_out": (_set(STATE, lambda x: x.index_fill(1, torch.tensor([0]), 3.5)), "outside the range"),
    # dtypes
    "int_state": (_set(STATE, lambda x: x.long()), "dtype"),
    "double_image": (_set(RGB, lambda x: x.double()), "dtype"),
    "uint8_image": (_set(IR, lambda x: (x * 255).to(torch.uint8)), "dtype"),
    "bool_image": (_set(RGB, lambda x: x > 0.5), "dtype"),
    "half_state": (_set(STATE, lambda x: x.half()), "dtype"),
    # layouts
    "hwc_image": (_set(RGB, lambda x: x.permute(0, 2, 3, 1)), "shape mismatch"),
    "no_batch_dim": (_set(IR, lambda x: x[0]), "shape mismatch"),
    "extra_dim": (_set(RGB, lambda x: x[:, None]), "shape mismatch"),
    "wrong_image_size": (_set(IR, lambda x: x[..., :8, :8]), "shape mismatch"),
    "short_state": (_set(STATE, lambda x: x[:, :3]), "shape mismatch"),
    "numpy_state": (_set(STATE, lambda x: x.numpy()), "shape mismatch"),
    "list_image": (_set(RGB, lambda x: x.tolist()), "shape mismatch"),
    # keys
    "missing_rgb": (_drop(RGB), "missing modality"),
    "missing_ir": (_drop(IR), "missing modality"),
    "missing_state": (_drop(STATE), "missing modality"),
    "empty_batch": (lambda shield, batch: {}, "missing modality"),
    # batch changes
    "inconsistent_batch": (_set(IR, lambda x: torch.cat([x, x])), "inconsistent batch"),
    "batch_grows_between_steps": (lambda shield, batch: (shield.select_action(dict(batch)),
                                                          {k: torch.cat([v, v]) for k, v in batch.items()})[1],
                                  "internal error"),
    # nominal
    "nominal_raises": (_patch("chunker.chunk", _raise("nominal exploded")), "nominal exploded"),
    "nominal_nan_chunk": (_patch("chunker.chunk", lambda b: torch.full((1, 16, 2), float("nan"))), "nominal fault"),
    "nominal_empty_chunk": (_patch("chunker.chunk", lambda b: torch.zeros(1, 0, 2)), "malformed nominal chunk"),
    "nominal_wrong_batch": (_patch("chunker.chunk", lambda b: torch.zeros(3, 16, 2)), "malformed nominal chunk"),
    "nominal_wrong_ndim": (_patch("chunker.chunk", lambda b: torch.zeros(1, 2)), "malformed nominal chunk"),
    "nominal_huge_action": (_patch("nominal_post", lambda a: a * 0 + 1e6), "nominal action outside the range"),
    "nominal_wrong_action_dim": (_patch("nominal_post", lambda a: torch.zeros(1, 16, 3)), "actions of size 3"),
    # world model
    "wm_filter_raises": (_patch("wm.model.filter_step", _raise("WM exploded")), "WM exploded"),
    "wm_imagine_raises": (_patch("wm.model.imagine", _raise("imagination exploded")), "imagination exploded"),
    "wm_imagine_nan": (_patch("wm.model.imagine", lambda z, a, sample=False: torch.full((z.shape[0], a.shape[1],
                                                                                      z.shape[1]), float("nan"))),
                       "non-finite predicted failure probability"),
    "wm_margin_wrong_shape": (_patch("wm.model.margin", lambda z: torch.zeros(3)), "failure probabilities have shape"),
    "wm_imagine_wrong_shape": (_patch("wm.model.imagine", lambda z, a, sample=False: z[:, None]), "imagined latents"),
    "wm_preprocessor_raises": (_patch("wm_pre", _raise("normaliser exploded")), "normaliser exploded"),
}


def _inject_one(parts, fault: str):  # noqa: F811
    shield = make_shield(parts, eps=0.99, n_execute=8)
    shield.reset()
    _env, obs = env_obs(seed=0)
    batch = to_batch(obs)
    inject, _ = FAULTS[fault]
    batch = inject(shield, batch)
    action = shield.select_action(batch)
    decision = shield.last_decision
    return action, decision


@pytest.mark.parametrize("fault", sorted(FAULTS))
def test_every_fault_fails_closed_and_names_its_cause(parts, fault):  # noqa: F811
    action, decision = _inject_one(parts, fault)
    reason = " ".join(map(str, decision["reason"]))
    assert all(decision["intervened"]), f"{fault}: the shield executed the nominal ({reason})"
    assert torch.equal(action.cpu(), torch.zeros_like(action.cpu())), f"{fault}: not the zero fallback"
    assert FAULTS[fault][1] in reason, f"{fault}: the reason {reason!r} does not name the fault"


def test_fault_matrix_summary(parts, capsys):  # noqa: F811
    """The whole matrix in one pass, printed as handled / total (the README quotes it)."""
    unhandled = {}
    for fault in sorted(FAULTS):
        action, decision = _inject_one(parts, fault)
        reason = " ".join(map(str, decision["reason"]))
        if not (all(decision["intervened"]) and not action.abs().sum() and FAULTS[fault][1] in reason):
            unhandled[fault] = reason
    handled = len(FAULTS) - len(unhandled)
    with capsys.disabled():
        print(f"\nshield fault-injection matrix: {handled} / {len(FAULTS)} fault kinds handled fail-closed")
    assert len(FAULTS) >= 30 and not unhandled, unhandled
    # and with no fault the shield does not intervene (eps 0.99 accepts the untrained world model's chunks)
    shield = make_shield(parts, eps=0.99, n_execute=8)
    shield.reset()
    _env, obs = env_obs(seed=0)
    shield.select_action(to_batch(obs))
    assert shield.last_decision["reason"] == ["accepted"], shield.last_decision
    assert np.isfinite(shield.last_decision["max_p_fail"][0])


def test_envelope_error_names_the_offending_channels_their_values_and_the_range():
    from lerobot_safety.policies.safety_shield.modeling_safety_shield import ShieldInputError, check_envelope

    lo, hi = torch.tensor([0.0, -1.0, 10.0]), torch.tensor([1.0, 1.0, 20.0])
    inside = torch.tensor([[0.5, 0.0, 15.0], [1.0, -1.0, 10.0]])  # the bounds themselves are inside
    check_envelope("observation.state", inside, (lo, hi), "observation")
    value = torch.tensor([[0.5, 1.5, 15.0], [0.5, 3.0, 9.0]])  # channel 1 in both envs (3.0 the worst), 2 in env 1
    with pytest.raises(ShieldInputError) as err:
        check_envelope("observation.state", value, (lo, hi), "observation", names=["x", "y", "z"])
    msg = str(err.value)
    assert "observation.state" in msg and "y = 3 (envs [0, 1]) outside [-1, 1]" in msg
    assert "z = 9 (envs [1]) outside [10, 20]" in msg and "x =" not in msg
    with pytest.raises(ShieldInputError, match=r"observation.state\[2\] = 9 \(envs \[1\]\)"):  # unnamed: key[index]
        check_envelope("observation.state", value, (lo, hi), "observation")
    # image-like bounds [C, 1, 1]: the channel is the colour channel, not the pixel
    img = torch.zeros(1, 3, 4, 4)
    img[0, 2, 1, 3] = 5.0
    with pytest.raises(ShieldInputError, match=r"img\[2\] = 5 \(envs \[0\]\) outside \[0, 1\]"):
        check_envelope("img", img, (torch.zeros(3, 1, 1), torch.ones(3, 1, 1)), "observation")
