"""TransitionBuffer: a fixed dataset, a ring buffer, index sampling."""

from __future__ import annotations

import numpy as np
import torch

from combou_core.buffers import TransitionBuffer


def block(start: int, n: int, obs_dim: int = 2):
    i = torch.arange(start, start + n, dtype=torch.float32)
    return i[:, None].repeat(1, obs_dim), -i[:, None], i * 10, i[:, None].repeat(1, obs_dim) + 0.5, (i % 2)


def test_from_arrays_and_gather():
    obs = np.arange(12, dtype=np.float32).reshape(6, 2)
    act = np.ones((6, 1), np.float32)
    buf = TransitionBuffer.from_arrays(obs, act, obs + 1, np.zeros(6, np.float32))
    assert (buf.size, buf.capacity, buf.obs_dim, buf.act_dim) == (6, 6, 2, 1)
    assert torch.equal(buf.rew, torch.zeros(6))  # no rewards given: zeros (an unlabeled source)
    b = buf.gather(torch.tensor([4, 0]))
    assert torch.equal(b.obs, torch.tensor([[8.0, 9.0], [0.0, 1.0]]))
    assert torch.equal(b.next_obs, b.obs + 1)
    assert b.rew.shape == (2,) and b.done.shape == (2,) and b.act.shape == (2, 1)
    assert all(t.dtype == torch.float32 for t in b)


def test_ring_buffer_overwrites_the_oldest():
    buf = TransitionBuffer(5, 2, 1)
    buf.add(*block(0, 3))
    assert (buf.size, buf.ptr) == (3, 3)
    buf.add(*block(3, 4))  # 7 written into 5 slots: 0 and 1 are gone
    assert (buf.size, buf.ptr) == (5, 2)
    assert sorted(buf.obs[:, 0].tolist()) == [2.0, 3.0, 4.0, 5.0, 6.0]
    assert torch.equal(buf.rew, buf.obs[:, 0] * 10) and torch.equal(buf.act[:, 0], -buf.obs[:, 0])
    buf.add(*block(100, 12))  # a block larger than the buffer keeps its newest rows
    assert sorted(buf.obs[:, 0].tolist()) == [107.0, 108.0, 109.0, 110.0, 111.0]
    assert buf.size == 5
    buf.add(*block(0, 0))  # empty add is a no-op
    assert buf.size == 5


def test_sampling_stays_within_the_filled_part():
    buf = TransitionBuffer(1000, 2, 1)
    buf.add(*block(0, 10))
    idx = buf.sample_indices(5000)
    assert int(idx.min()) == 0 and int(idx.max()) == 9
    b = buf.sample(64)
    assert b.obs.shape == (64, 2) and bool((b.obs[:, 0] < 10).all())
    g1, g2 = torch.Generator().manual_seed(1), torch.Generator().manual_seed(1)
    assert torch.equal(buf.sample_indices(50, g1), buf.sample_indices(50, g2))
