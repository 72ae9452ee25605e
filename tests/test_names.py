import pytest

from lac.data.names import PAPER_ENVS, UnknownDatasetError, parse


@pytest.mark.parametrize("env", PAPER_ENVS)
@pytest.mark.parametrize("task", ["", "-task1", "-task2", "-task3", "-task4", "-task5"])
def test_every_paper_singletask_name_parses(env, task):
    name = parse(f"{env}-singletask{task}-v0")
    assert name.singletask
    assert name.base == f"{env}-v0"
    assert name.env_id.endswith("-v0") and "singletask" in name.env_id
    assert name.generatable == (not env.startswith(("antmaze", "humanoidmaze")))


@pytest.mark.parametrize(
    "bad",
    [
        "puzzle-3x3-singletask-v0",
        "puzzle-9x9-play-v0",
        "antmaze-large-play-v0",
        "puzzle-3x3-play-singletask-task6-v0",
        "scene-play-v1",
        "",
    ],
)
def test_unknown_names_are_refused_with_the_expected_form(bad):
    with pytest.raises(UnknownDatasetError, match="singletask"):
        parse(bad)


def test_num_subtasks():
    assert parse("puzzle-3x3-play-v0").num_subtasks == 9
    assert parse("puzzle-4x4-play-v0").num_subtasks == 16
    assert parse("scene-play-v0").num_subtasks == 5
    assert parse("antmaze-large-navigate-v0").num_subtasks == 1
