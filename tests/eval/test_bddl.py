"""stmerge_eval.sim.bddl: every shipped LIBERO task file parses; malformed ones raise clear errors."""

import pytest

from stmerge_eval.sim import bddl

COUNTS = {"libero_spatial": 10, "libero_object": 10, "libero_goal": 10, "libero_10": 10, "libero_90": 90}


@pytest.mark.parametrize("suite", bddl.SUITES)
def test_every_shipped_file_parses(suite):
    tasks = bddl.load_suite(suite)
    assert len(tasks) == COUNTS[suite]
    for task in tasks:
        assert task.language and task.goal and task.init


def test_a_spatial_task_reads_as_written():
    task = next(t for t in bddl.load_suite("libero_spatial") if t.name.startswith("pick_up_the_black_bowl_between"))
    assert task.language == "Pick the akita black bowl between the plate and the ramekin and place it on the plate"
    assert task.objects["akita_black_bowl_2"] == "akita_black_bowl" and task.fixtures["main_table"] == "table"
    assert task.goal == (("On", "akita_black_bowl_1", "plate_1"),)
    region = task.region("main_table_between_plate_ramekin_region")
    assert region.ranges == ((-0.06, 0.19, -0.04, 0.21),) and region.target == "main_table"
    assert task.region("main_table_cabinet_region").yaw_rotation[0][0] == pytest.approx(2.6613777765410678)
    assert task.resolve("plate_1") == ("object", "plate_1", None)
    assert task.resolve("main_table_plate_region") == ("region", "main_table", "plate_region")
    assert task.resolve("wooden_cabinet_1_top_region") == ("region", "wooden_cabinet_1", "top_region")
    objects = next(t for t in bddl.load_suite("libero_object") if t.name.startswith("pick_up_the_alphabet_soup"))
    assert objects.resolve("basket_1_contain_region") == ("region", "basket_1", "contain_region")
    with pytest.raises(KeyError, match="names no object"):
        objects.resolve("shelf_3_top")


GOOD = """(define (problem p) (:domain robosuite) (:language Put it there)
  (:regions (r (:target main_table) (:ranges ((0 0 0.1 0.1)))))
  (:fixtures main_table - table) (:objects a b - bowl) (:obj_of_interest a)
  (:init (On a main_table_r)) (:goal (And (On a b))))"""


@pytest.mark.parametrize("text,message", [
    (GOOD.replace("(:goal (And (On a b))))", "(:goal (And (On a b)))"), "1 unclosed"),
    (GOOD + ")", "unbalanced"),
    (GOOD.replace("(:language Put it there)", ""), "missing sections \\[':language'\\]"),
    (GOOD.replace("(On a b)", "(Near a b)"), "unknown predicate 'Near'"),
    (GOOD.replace("(On a b)", "(On a)"), "On takes 2 argument"),
    (GOOD.replace("a b - bowl", "a b bowl"), "have no type"),
    (GOOD.replace("(0 0 0.1 0.1)", "(0 0 x 0.1)"), "lists of numbers"),
    (GOOD.replace("(And (On a b))", "(On a b)"), "one \\(And"),
    (GOOD.replace("(:obj_of_interest a)", "(:obj_of_interest z)"), "'z' names no object"),
])
def test_malformed_files_raise(text, message):
    assert bddl.parse_task(GOOD, "s", "good").goal == (("On", "a", "b"),)
    with pytest.raises(bddl.BDDLError, match=message):
        bddl.parse_task(text, "s", "bad")


def test_unknown_suite():
    with pytest.raises(ValueError, match="unknown suite 'libero_100'"):
        bddl.load_suite("libero_100")
