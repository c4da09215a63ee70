"""The N-1 chi-squared test against hand-computed values and the paper's Table II."""
import math

import pytest

from magcla_ros.core.evaluation import stats


def test_statistic_and_p_match_a_hand_computed_table() -> None:
    # [[91, 9], [82, 18]], N = 200: ad - bc = 1638 - 738 = 900;
    # chi2_{N-1} = 900^2 * 199 / (100 * 100 * 173 * 27) = 161190000 / 46710000 = 3.45087...
    chi2, p = stats.n_minus_1_chi_squared([[91, 9], [82, 18]])
    assert chi2 == pytest.approx(161_190_000 / 46_710_000, rel=1e-12)
    assert p == pytest.approx(math.erfc(math.sqrt(chi2 / 2)), rel=1e-12)
    assert p == pytest.approx(0.063219, abs=1e-6)


def test_n_minus_1_is_pearson_times_n_minus_1_over_n() -> None:
    table = [[12, 5], [7, 14]]
    a, b, c, d = 12, 5, 7, 14
    n = a + b + c + d
    pearson = (a * d - b * c) ** 2 * n / ((a + b) * (c + d) * (a + c) * (b + d))
    chi2, _ = stats.n_minus_1_chi_squared(table)
    assert chi2 == pytest.approx(pearson * (n - 1) / n, rel=1e-12)


def test_one_dof_tail_at_known_quantiles() -> None:
    # chi2(1) critical values: 3.841459 at 0.05, 6.634897 at 0.01, 10.827566 at 0.001.
    assert stats.chi_squared_1dof_p(3.841459) == pytest.approx(0.05, abs=1e-6)
    assert stats.chi_squared_1dof_p(6.634897) == pytest.approx(0.01, abs=1e-6)
    assert stats.chi_squared_1dof_p(10.827566) == pytest.approx(0.001, abs=1e-7)
    assert stats.chi_squared_1dof_p(0.0) == 1.0


@pytest.mark.parametrize('sr_a, sr_b, printed', [
    (0.91, 0.82, '6e-2'),   # block, MAGCLA+SHER vs MAGCLA+HER
    (0.82, 0.76, '3e-1'),   # block, MAGCLA+HER vs DDPG+HER
    (0.95, 0.87, '5e-2'),   # egg, MAGCLA+SHER vs MAGCLA+HER
    (0.95, 0.76, '1e-4'),   # egg, MAGCLA+SHER vs MADDPG+SHER
    (0.95, 0.83, '7e-3'),   # egg, MAGCLA+SHER vs DDPG+HER
    (0.76, 0.83, '2e-1'),   # egg, MADDPG+SHER vs DDPG+HER
])
def test_generalizability_reproduces_table_ii(sr_a: float, sr_b: float, printed: str) -> None:
    p = stats.generalizability_p(round(sr_a * 100), 100, round(sr_b * 100), 100)
    assert stats.format_p(p) == printed


@pytest.mark.parametrize('rd_a, rd_b, printed', [
    (0.33, 0.48, '3e-2'),   # block, MAGCLA+SHER vs MADDPG+SHER
    (0.33, 0.47, '4e-2'),   # block, MAGCLA+SHER vs DDPG+HER
    (0.48, 0.47, '9e-1'),   # block, MADDPG+SHER vs DDPG+HER
    (0.29, 0.62, '3e-6'),   # egg, MAGCLA+SHER vs MADDPG+SHER
    (0.29, 0.56, '1e-4'),   # egg, MAGCLA+SHER vs DDPG+HER
    (0.34, 0.62, '8e-5'),   # egg, MAGCLA+HER vs MADDPG+SHER
    (0.34, 0.56, '2e-3'),   # egg, MAGCLA+HER vs DDPG+HER
])
def test_adaptability_on_average_rd_reproduces_table_ii(rd_a: float, rd_b: float,
                                                        printed: str) -> None:
    assert stats.format_p(stats.adaptability_p(rd_a, rd_b, 100)) == printed


def test_test_is_symmetric_and_identical_proportions_give_p_one() -> None:
    assert stats.generalizability_p(30, 100, 50, 100) == pytest.approx(
        stats.generalizability_p(50, 100, 30, 100), rel=1e-15)
    assert stats.generalizability_p(40, 100, 40, 100) == pytest.approx(1.0)


def test_degenerate_tables_give_no_evidence() -> None:
    assert stats.n_minus_1_chi_squared([[0, 100], [0, 100]]) == (0.0, 1.0)
    assert stats.n_minus_1_chi_squared([[0, 0], [3, 4]]) == (0.0, 1.0)


def test_proportion_table_clips_and_rounds() -> None:
    assert stats.proportion_table(-0.05, 1.2, 100) == [[0, 100], [100, 0]]
    assert stats.proportion_table(0.334, 0.476, 100) == [[33, 67], [48, 52]]


def test_bad_input_is_refused() -> None:
    with pytest.raises(ValueError):
        stats.n_minus_1_chi_squared([[1, 2, 3], [4, 5, 6]])
    with pytest.raises(ValueError):
        stats.n_minus_1_chi_squared([[-1, 2], [3, 4]])
    with pytest.raises(ValueError):
        stats.success_table(101, 100, 5, 100)


def test_format_p() -> None:
    assert stats.format_p(0.0632) == '6e-2'
    assert stats.format_p(0.8) == '8e-1'
    assert stats.format_p(2.95e-6) == '3e-6'
    assert stats.format_p(1.0) == '1e+0'
    assert stats.format_p(0.0) == '0e+0'


def _evaluation(successes: dict[str, int], average_rd: float, start: int = 0) -> dict:
    return {'task': 'block', 'seeds': 'test set', 'malfunction_at': start,
            'average_rd': average_rd,
            'malfunctions': {name: {'successes': s, 'trials': 100, 'sr': s / 100}
                             for name, s in successes.items()}}


def test_fault_training_comparison_tests_each_condition_and_refuses_unlike_runs(
        load_tool) -> None:
    tool = load_tool('compare_fault_training')
    a = _evaluation({'none': 66, 'thumb': 40}, 0.30)
    b = _evaluation({'none': 66, 'thumb': 18}, 0.61)
    table = tool.comparison_markdown(a, b, 'faults', 'control')
    assert '| healthy | 0.66 | 0.66 | 1e+0 |' in table  # identical counts: p = 1
    thumb_p = stats.generalizability_p(40, 100, 18, 100)
    assert f'| No Thumb | 0.40 | 0.18 | {stats.format_p(thumb_p)} |' in table
    assert thumb_p < 0.01
    rd_p = stats.adaptability_p(0.30, 0.61, 100)
    assert f'| Ave rd (fingers) | 0.30 | 0.61 | {stats.format_p(rd_p)} |' in table
    with pytest.raises(SystemExit, match='malfunction_at'):
        tool.comparison_markdown(a, _evaluation({'none': 66, 'thumb': 18}, 0.61, start=30),
                                 'faults', 'control')


def test_fault_training_plot_intervals_and_chart(tmp_path, monkeypatch, load_tool) -> None:
    import json
    import sys
    tool = load_tool('plot_fault_training')
    low, high = tool.wilson_interval(50, 100)
    assert low == pytest.approx(0.4038, abs=1e-4) and high == pytest.approx(0.5962, abs=1e-4)
    low, high = tool.wilson_interval(0, 100)
    assert low == 0.0 and high == pytest.approx(0.0370, abs=1e-4)  # no zero-width interval
    with pytest.raises(ValueError):
        tool.wilson_interval(0, 0)
    names = ('none', 'thumb', 'index', 'middle', 'ring', 'little', 'wrist')
    paths = []
    for start in (0, 30):
        path = tmp_path / f'at{start}.json'
        path.write_text(json.dumps(_evaluation({name: 40 for name in names}, 0.2, start)))
        paths.append(f'arm={path}')
    out = tmp_path / 'chart.png'
    monkeypatch.setattr(sys, 'argv', ['plot', '--out', str(out), *paths])
    assert tool.main() == 0
    assert out.read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'
    partial = tmp_path / 'partial.json'
    partial.write_text(json.dumps(_evaluation({'none': 40, 'thumb': 10}, 0.2)))
    monkeypatch.setattr(sys, 'argv', ['plot', '--out', str(out), f'arm={partial}'])
    with pytest.raises(SystemExit, match='--malfunction all'):
        tool.main()


def test_validation_means_average_each_window_and_refuse_a_non_run(tmp_path,
                                                                   load_tool) -> None:
    import json
    import numpy as np
    tool = load_tool('validation_means')
    epochs = np.array([5, 10, 95, 100, 105, 200, 205])
    success = np.array([0.0, 0.2, 0.4, 0.6, 0.5, 0.7, 0.9])
    means = tool.window_means(epochs, success, 100)
    assert means[0] == (1, 100, 4, pytest.approx(0.3))  # epoch 100 is in the first window
    assert means[1] == (101, 200, 2, pytest.approx(0.6))
    assert means[2] == (201, 300, 1, pytest.approx(0.9))
    assert tool.window_means(np.array([], dtype=int), np.array([]), 100) == []
    with pytest.raises(ValueError, match='window'):
        tool.window_means(epochs, success, 0)
    run = tmp_path / 'run'
    run.mkdir()
    (run / 'run.json').write_text(json.dumps({'algo': 'ddpg', 'replay': 'her', 'task': 'egg',
                                              'seed': 0}))
    (run / 'progress.csv').write_text('epoch,validation_success\n4,\n5,0.1\n10,0.3\n')
    table = tool.means_markdown([str(run)], 100)
    assert f'| DDPG+HER (egg, `{run}`) | 0.20 (2) |' in table
    with pytest.raises(ValueError, match='no env_steps column'):
        tool.means_markdown([str(run)], 100, 'env_steps')
    with pytest.raises(ValueError, match='not a training run folder'):
        tool.means_markdown([str(tmp_path)], 100)

    # By environment steps: a four-worker run collects 4x the steps per epoch, so its epochs
    # 5 and 10 fall in the second and fourth windows of 10 steps where the other's fall in one.
    four = tmp_path / 'four'
    four.mkdir()
    (four / 'run.json').write_text((run / 'run.json').read_text())
    (four / 'progress.csv').write_text('epoch,env_steps,validation_success\n'
                                       '5,20,0.5\n10,40,0.7\n')
    (run / 'progress.csv').write_text('epoch,env_steps,validation_success\n'
                                      '4,4,\n5,5,0.1\n10,10,0.3\n')
    table = tool.means_markdown([str(run), str(four)], 10, 'env_steps')
    header = table.splitlines()[0]
    assert header == '| run | env steps 0-10 | env steps 10-20 | env steps 30-40 |'
    assert tool.span_name(500_001, 1_000_000, 'env_steps') == 'env steps 500k-1M'
    assert tool.span_name(1_000_001, 1_500_000, 'env_steps') == 'env steps 1M-1.5M'
    assert f'| DDPG+HER (egg, `{run}`) | 0.20 (2) | - | - |' in table
    assert f'| DDPG+HER (egg, `{four}`) | - | 0.50 (1) | 0.70 (1) |' in table
    with pytest.raises(ValueError, match='x axis'):
        tool.means_markdown([str(run)], 10, 'updates')


def test_critic_bias_returns_and_a_toy_run(tmp_path, load_tool) -> None:
    from magcla_ros.core.learning.train_config import load_train_config
    from magcla_ros.core.training.loop import train

    import numpy as np

    tool = load_tool('critic_bias')
    returns = tool.discounted_returns(np.array([[-1.0, -1.0, 0.0], [0.0, -1.0, -1.0]]), 0.5)
    np.testing.assert_allclose(returns, [[-1.5, -1.0, 0.0], [-0.75, -1.5, -1.0]])
    run_dir = tmp_path / 'run'
    # fp32: the loss graph below computes in the run's precision, critic_values in fp32 always.
    train(load_train_config('smoke', {'task': 'toy', 'epochs': 1, 'threads': 1,
                                      'precision': 'fp32'}), run_dir,
          progress_bar=False)
    row = tool.measure(run_dir, episodes=3, extra=4)
    assert row['configuration'] == 'MAGCLA+SHER' and len(row['bias_per_agent']) == 3
    assert -1.0 / (1.0 - row['gamma']) <= row['return_mean'] <= 0.0
    assert row['bias_mean'] == pytest.approx(row['q_mean'] - row['return_mean'])
    assert row['bias_mean'] == pytest.approx(np.mean(row['bias_per_agent']))
    assert row['tail_bound'] == pytest.approx(row['gamma'] ** 4 / (1.0 - row['gamma']))
    assert 0.0 <= row['success_at_T'] <= 1.0
    assert len(set(row['bias_per_agent'])) == 3  # three critics, three biases

    # The tool's Q is the one the trainer regresses: the learner's own loss graph, on the
    # same (normalized) states, goals and actions, gives the same mean.
    import torch

    from magcla_ros.core.learning.replay import TransitionBatch
    from magcla_ros.core.training.warm_start import learner_from_checkpoint

    learner = learner_from_checkpoint(run_dir)
    layout, rng, size = learner.layout, np.random.default_rng(0), 16
    obs = rng.normal(size=(size, layout.obs_dim)).astype(np.float32)
    goal = rng.normal(size=(size, layout.goal_dim)).astype(np.float32)
    actions = rng.uniform(-1, 1, size=(size, layout.n_actuators)).astype(np.float32)
    zeros = np.zeros((1, size), dtype=np.int64)
    batch = TransitionBatch(obs=obs[None], goal=goal[None], actions=actions[None],
                            prev_actions=np.zeros_like(actions)[None], next_obs=obs[None],
                            rewards=np.zeros((1, size), dtype=np.float32), episode=zeros,
                            t=zeros, future_t=zeros + 1, relabelled=zeros.astype(bool))
    values = tool.critic_values(learner, obs, goal, actions)
    assert values.shape == (3, size)
    with torch.no_grad():
        q_mean = learner._losses(batch)[2].item()
    assert values.mean() == pytest.approx(q_mean, rel=1e-5)


def test_sign_test_matches_the_binomial_by_hand() -> None:
    # 8 against 2: P(X <= 2) for Binomial(10, 1/2) is (1 + 10 + 45) / 1024, doubled.
    assert stats.sign_test_p(8, 2) == pytest.approx(2 * 56 / 1024)
    assert stats.sign_test_p(2, 8) == stats.sign_test_p(8, 2)
    assert stats.sign_test_p(5, 5) == 1.0 and stats.sign_test_p(0, 0) == 1.0
    assert stats.sign_test_p(10, 0) == pytest.approx(2 / 1024)
    with pytest.raises(ValueError, match='non-negative'):
        stats.sign_test_p(-1, 3)
