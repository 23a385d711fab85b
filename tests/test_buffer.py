import torch

from cuprl.training.buffer import ReplayBuffer


def _rows(start, n, obs_dim=3, act_dim=2):
    ids = torch.arange(start, start + n, dtype=torch.float32)
    return {
        "obs": ids[:, None].expand(n, obs_dim),
        "action": ids[:, None].expand(n, act_dim),
        "reward": ids,
        "next_obs": ids[:, None].expand(n, obs_dim) + 0.5,
        "terminated": torch.zeros(n),
        "source_mean": ids[:, None, None].expand(n, 2, act_dim),
    }


def test_wraps_around_overwriting_oldest():
    buf = ReplayBuffer(5, 3, 2, {"source_mean": (2, 2)})
    buf.add(**_rows(0, 4))
    buf.add(**_rows(4, 3))  # 4, 5, 6 -> slots 4, 0, 1
    assert len(buf) == 5 and buf.pos == 2
    assert buf.data["reward"].tolist() == [5.0, 6.0, 2.0, 3.0, 4.0]
    assert torch.equal(buf.data["source_mean"][0], torch.full((2, 2), 5.0))


def test_samples_are_consistent_rows():
    buf = ReplayBuffer(100, 3, 2, {"source_mean": (2, 2)}, seed=1)
    buf.add(**_rows(0, 50))
    b = buf.sample(64)
    assert torch.equal(b["obs"][:, 0], b["reward"]) and torch.equal(b["next_obs"][:, 0], b["reward"] + 0.5)
    assert torch.equal(b["source_mean"][:, 1, 0], b["reward"])
    assert b["reward"].max() < 50


def test_save_load_round_trip_continues_sampling_identically():
    a = ReplayBuffer(8, 3, 2, {"source_mean": (2, 2)}, seed=3)
    a.add(**_rows(0, 11))  # wrapped
    a.sample(4)
    state = a.state_dict()
    b = ReplayBuffer(8, 3, 2, {"source_mean": (2, 2)}, seed=99)
    b.load_state_dict(state)
    assert (b.size, b.pos) == (a.size, a.pos)
    for k in a.data:
        assert torch.equal(a.data[k], b.data[k])
    for _ in range(3):
        sa, sb = a.sample(5), b.sample(5)
        assert all(torch.equal(sa[k], sb[k]) for k in sa)


def test_add_rejects_missing_fields():
    buf = ReplayBuffer(4, 3, 2, {"source_mean": (2, 2)})
    rows = _rows(0, 2)
    del rows["source_mean"]
    try:
        buf.add(**rows)
    except KeyError as e:
        assert "source_mean" in str(e)
    else:
        raise AssertionError("missing field accepted")


def test_newest_rows_follow_the_ring():
    buf = ReplayBuffer(5, 1, 1)
    for start in (0, 3, 6):  # 9 transitions into 5 slots: the ring wraps
        n = 3
        vals = torch.arange(start, start + n, dtype=torch.float32)[:, None]
        buf.add(obs=vals, action=vals, reward=vals[:, 0], next_obs=vals, terminated=vals[:, 0] * 0)
    assert buf.newest("obs", 3)[:, 0].tolist() == [6.0, 7.0, 8.0]
    assert buf.newest("obs", 99)[:, 0].tolist() == [4.0, 5.0, 6.0, 7.0, 8.0]
