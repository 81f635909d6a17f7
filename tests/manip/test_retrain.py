"""The retraining recipe: its demo files name real tasks, and its summary reads the evaluations."""

import json

from manip.retrain import DEMO_FILES, EVAL_TASKS, FIVE_TASKS, summarise
from ovmm.world.tasks import TASKS


def test_demo_files_cover_every_evaluated_task_and_never_draw_a_demo_twice():
    assert {t for spec in DEMO_FILES for t in spec.tasks} == set(EVAL_TASKS) <= set(TASKS)
    assert len({spec.name for spec in DEMO_FILES}) == len(DEMO_FILES)
    # A demo's draw is (seed, task, layout, attempt): one task in two files needs two seeds.
    cells = [(spec.seed, task) for spec in DEMO_FILES for task in spec.tasks]
    assert len(cells) == len(set(cells))
    assert set(FIVE_TASKS) < set(EVAL_TASKS)


def test_summary_has_the_per_task_per_layout_and_per_pool_tables(tmp_path):
    for pool, rate in (("train", 1.0), ("heldout", 0.5)):
        (tmp_path / pool).mkdir()
        for task in FIVE_TASKS:
            episodes = [{"layout": 0, "success": rate == 1.0}, {"layout": 1, "success": True}]
            (tmp_path / pool / f"{task}.json").write_text(json.dumps({
                "task": task, "success_rate": (rate + 1.0) / 2 if rate < 1 else 1.0,
                "per_layout": {"0": rate, "1": 1.0}, "episodes": episodes}))
    table = summarise(tmp_path)
    assert table["train"]["mean_five_tasks"] == 1.0
    assert table["heldout"]["mean_five_tasks"] == 0.75
    assert table["heldout"]["per_task"]["turn_on_stove"]["per_layout"] == {"0": 0.5, "1": 1.0}
    assert table["heldout"]["per_task"]["turn_on_stove"]["episodes"] == 2
