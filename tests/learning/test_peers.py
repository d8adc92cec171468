"""benchmarks/peers.py: every agent (Stable-Baselines3 DQN and PPO, tabular Q-learning, the project's learners)
trains on the same environment for the same budget of plays and is evaluated with the same rollouts."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "benchmarks"))

import peers  # noqa: E402

pytest.importorskip("stable_baselines3")


@pytest.fixture(scope="module")
def plate(tmp_path_factory, reference0):
    path = tmp_path_factory.mktemp("plate") / "ref0.parquet"
    reference0.write(path)
    return path


@pytest.mark.parametrize("agent", ["dqn", "ppo", "tabular", "plan", "nfq"])
def test_every_agent_spends_its_budget_of_plays_and_is_evaluated_alike(plate, agent):
    result = peers._run((plate, "ref0", agent, 0, 220, 2, "one"))
    if agent in peers.PEERS:
        assert result["plays"] == 220                                  # the peers count plays: exactly the budget
    else:                                                              # ours train 2 episodes of at most 110 plays
        assert 2 <= result["plays"] <= 220 and result["plays"] == result["transitions"]
    final = result["final"]
    assert final["rollouts"] == 2 and final["max_plays"] == 300 and 0.0 <= final["success_rate"] <= 1.0
    assert (result["agent"], result["budget"], result["seed"]) == (agent, 220, 0)


def test_ppo_rollouts_fit_the_budget():
    assert peers.ppo_rollout_plays(2200) == 1100 and peers.ppo_rollout_plays(22000) == 2200
    assert peers.ppo_rollout_plays(220) == 110 and peers.ppo_rollout_plays(50) == 110


def test_tabular_q_learning_learns_the_way_on_a_line():
    # Cells of 1 mm on a 10 x 1 mm strip: note 1 moves 1 mm right, note 0 left; Q of "right" grows along the way.
    import gymnasium

    class Strip(gymnasium.Env):
        observation_space = gymnasium.spaces.Box(0.0, 10.0, shape=(1, 2), dtype=np.float32)
        action_space = gymnasium.spaces.Discrete(2)

        def reset(self, *, seed=None, options=None):
            super().reset(seed=seed)
            self.x = 0.5
            return np.array([[self.x, 0.5]], np.float32), {}

        def step(self, action):
            before = self.x
            self.x = float(np.clip(self.x + (1.0 if action == 1 else -1.0), 0.0, 9.9))
            done = self.x >= 8.5
            return np.array([[self.x, 0.5]], np.float32), self.x - before, done, False, {}

    q = peers.TabularQ((10.0, 1.0), 1, 2, peers.TabularConfig(), seed=0)
    q.learn(gymnasium.wrappers.TimeLimit(Strip(), 30), 2000, seed=0)
    assert all(q.act(np.array([[x + 0.5, 0.5]])) == 1 for x in range(8))


def test_the_table_names_every_seed_and_the_ratio_to_dp():
    rows = [{"plate": "ref0", "agent": "dqn", "seed": s, "budget": 2200,
             "final": {"success_rate": r, "median_plays": m}} for s, r, m in ((0, 0.0, float("nan")), (1, 0.5, 90.0))]
    text = peers.table(rows, ["ref0"], ["dqn"], [2200], [0, 1], {"ref0": 45.0})
    assert "| ref0 | 2,200 (20) | dqn | 0% | 50%, 90 | 0% | 2.00 |" in text
