"""tools/reproduce.py: the campaign's run list, names and folders (no training here)."""
import pathlib

import pytest

REPO = pathlib.Path(__file__).resolve().parents[1]


def test_campaign_order_names_and_folders(load_tool) -> None:
    tool = load_tool('reproduce')
    runs = tool.selected_runs(None, [0])
    names = [run.name for run in runs]
    assert names[:8] == [f'{task}-{config}' for task in ('block', 'egg') for config in (
        'magcla-sher', 'ddpg-her', 'magcla-her', 'maddpg-sher')]
    assert names[8:] == ['block-magcla-sher-agent', 'block-magcla-sher-paper-4w']
    four_workers = runs[-1]
    assert (four_workers.preset, four_workers.random_scope) == ('paper-4w', None)
    assert four_workers.run_id == 'block-magcla-sher-paper-4w-s0'
    assert four_workers.model == REPO / 'models' / 'block-magcla-sher-paper-4w'
    assert four_workers.results == REPO / 'results' / 'block-magcla-sher-paper-4w-s0'
    assert runs[0].preset is None and runs[0].model == REPO / 'models' / 'block-magcla-sher'
    seeded = tool.selected_runs(['egg-ddpg-her'], [0, 1])
    assert [run.run_id for run in seeded] == ['egg-ddpg-her-s0', 'egg-ddpg-her-s1']
    assert seeded[1].model == REPO / 'models' / 'egg-ddpg-her-s1'


def test_unknown_run_is_refused_with_the_known_names(load_tool) -> None:
    tool = load_tool('reproduce')
    with pytest.raises(SystemExit, match=r"unknown run\(s\) \['egg-magcla-shr'\].*egg-ddpg-her"):
        tool.selected_runs(['egg-magcla-shr'], [0])
