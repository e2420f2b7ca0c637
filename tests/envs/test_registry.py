import pytest

from tclewm_rl.envs import list_suites, list_tasks, make_env, registry


def test_list_suites_fixed_order():
    assert list_suites() == ["spatial", "object", "goal", "long"]


def test_unknown_suite_lists_valid_names():
    with pytest.raises(KeyError, match="valid suites: \\['spatial', 'object', 'goal', 'long'\\]"):
        make_env("nope", "x")


def test_unknown_task_lists_valid_names():
    with pytest.raises(KeyError, match="pick_place_bowl"):
        make_env("smoke", "does_not_exist")


def test_missing_suite_module_means_no_tasks(monkeypatch, caplog):
    monkeypatch.setattr(registry, "SUITES", registry.SUITES + ("future_suite",))
    registry._load.cache_clear()
    try:
        assert list_tasks("future_suite") == []
        assert "has no tasks yet" in caplog.text
        with pytest.raises(registry.SuiteNotAvailable, match="module tclewm_rl.envs.tasks.future_suite"):
            registry.get_task("future_suite", "anything")
    finally:
        registry._load.cache_clear()


def test_task_ids_are_list_positions():
    for suite in list_suites() + list(registry.EXTRA_SUITES):
        for i, name in enumerate(list_tasks(suite)):
            assert registry.task_id(suite, name) == i
