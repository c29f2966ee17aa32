"""Every scene-seed range of the project, in one place, and the benchmark's named scene sets.

Training, tuning (validation) and benchmarking never share a scene: `tests/unit/test_grasp_bench.py`
asserts that these ranges are disjoint. A benchmark set is (difficulty, seed range, whether the
camera reports its pose with the pair); adding a difficulty from the scene generator is one line
in `BENCH_SETS`.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["TRAINING_SEEDS", "TEST_SEEDS", "VALIDATION_SEEDS", "STACK_SEEDS", "LEARNING_FLEET_SEEDS",
           "LEARNING_HELDOUT_SEEDS", "LEARNING_GATE_SEEDS", "LEAF_SEG_TRAINING_SEEDS",
           "LEAF_SEG_HELDOUT_SEEDS", "LEAF_VETO_VALIDATION_SEEDS", "BenchSet", "BENCH_SETS", "RESERVED_SEEDS"]

TRAINING_SEEDS = range(1000, 2000)  # the CNN's teacher data; the trainer's frozen validation 1900–1939 is inside
TEST_SEEDS = range(9001, 9011)  # unit and integration tests
VALIDATION_SEEDS = range(20000, 30000)  # planner tuning: every value chosen on these, never on a benchmark set
STACK_SEEDS = range(60000, 61000)  # bench/stack_bench.py
# bench/learning_bench.py (issue 11): the fresh plants the simulated fleet samples round after
# round, the held-out plants every served model is judged on, and the gate's frozen simulated set.
LEARNING_FLEET_SEEDS = range(30000, 31000)
LEARNING_HELDOUT_SEEDS = range(31000, 32000)
LEARNING_GATE_SEEDS = range(32000, 32200)  # also the trainer service's frozen physics set (TrainerSettings)
# The learned leaf segmenter (services/perception/leaf_seg_model, trained by
# `python -m services.trainer.leaf_seg_train`): its training scenes, and the held-out scenes its
# weights are checked on in tests/unit/test_learned_segmentation.py.
LEAF_SEG_TRAINING_SEEDS = range(63000, 64000)
LEAF_SEG_HELDOUT_SEEDS = range(64000, 64100)
# bench/leaf_veto_validation.py: where the grasp service's leaf veto threshold is chosen. A slice of
# VALIDATION_SEEDS that bench/validation.py's twins (20000–23999) and learning_headroom never use.
LEAF_VETO_VALIDATION_SEEDS = range(24000, 25000)
assert VALIDATION_SEEDS.start <= LEAF_VETO_VALIDATION_SEEDS.start and LEAF_VETO_VALIDATION_SEEDS.stop <= VALIDATION_SEEDS.stop


@dataclass(frozen=True)
class BenchSet:
    """A named benchmark set: which generator difficulty, which seeds, whether the pose is reported."""

    name: str
    difficulty: str | None  # None: easy/medium/hard by seed (scenes.difficulty_for)
    seeds: range
    camera_pose_reported: bool
    about: str


# The wider generator levels (services/sim/levels.py) make the three hard sets: tomato-like compound
# leaves at close range, whole neighbour plants overhanging the target, a tilted camera that reports
# no pose. The mixed set is the original easy/medium/hard cycle.
BENCH_SETS: dict[str, BenchSet] = {s.name: s for s in (
    BenchSet("mixed", None, range(50000, 55000), True, "easy/medium/hard in turn"),
    BenchSet("crowded", "crowded", range(55000, 56000), True,
             "neighbour plants in their own pots, leaves overhanging 5–15 cm above the target's"),
    BenchSet("compound", "compound", range(56000, 57000), True,
             "tomato-like compound leaves, leaflets down to 15 mm wide, 0.25–0.35 m range"),
    BenchSet("tilted-without-pose", "tilted_nopose", range(57000, 58000), False,
             "camera tilted 3–10°, no pose reported: the planner must find the vertical"),
)}

RESERVED_SEEDS: dict[str, range] = {"training": TRAINING_SEEDS, "test": TEST_SEEDS, "validation": VALIDATION_SEEDS,
                                    "stack": STACK_SEEDS, "learning_fleet": LEARNING_FLEET_SEEDS,
                                    "learning_heldout": LEARNING_HELDOUT_SEEDS, "learning_gate": LEARNING_GATE_SEEDS,
                                    "leaf_seg_training": LEAF_SEG_TRAINING_SEEDS, "leaf_seg_heldout": LEAF_SEG_HELDOUT_SEEDS}
