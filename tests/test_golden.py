"""Golden regression test: the tiny preset's actions and training loss, pinned (see tests/golden.py)."""

import torch
from golden import ARTIFACT, compute, library_versions, load


def test_outputs_match_the_pinned_ones():
    pinned, meta = load()
    now = compute()
    assert pinned.keys() == now.keys()
    versions = ", ".join(
        f"{k} {meta.get(k)} -> {v}" for k, v in library_versions().items() if meta.get(k) != v
    )
    for name, value in now.items():
        torch.testing.assert_close(
            value,
            pinned[name],
            rtol=1e-4,
            atol=1e-5,
            msg=lambda m, name=name: (
                f"{name} drifted from {ARTIFACT.name} (pinned for: {meta.get('reason')}; library changes: "
                f"{versions or 'none'}).\n{m}\nIf intended, run: python tests/golden.py --reason '...'"
            ),
        )


def test_pinned_outputs_are_meaningful():
    pinned, meta = load()
    assert meta["reason"] and all(meta.get(k) for k in ("torch", "timm", "transformers", "diffusers"))
    actions = pinned["actions"]
    assert actions.shape == (2, 12, 7) and torch.isfinite(actions).all()
    assert not torch.allclose(actions[0], actions[1])  # the rows see different observations
    assert not torch.allclose(actions[:, 0], actions[:, 4])  # and the model calls differ over time
    assert pinned["loss"].item() > 0
