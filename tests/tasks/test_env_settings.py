"""Which env settings a Stage-2 run's data must share with its task config (fmvla.tasks.registry)."""

from __future__ import annotations

from fmvla.config import task_env_and_expert_kwargs
from fmvla.tasks.registry import env_setting_differences


def test_settings_compare_through_defaults_json_and_nested_keys():
    configured = task_env_and_expert_kwargs("buttons")[0]
    assert env_setting_differences("buttons", configured, configured) == {}
    # a key the data lacks is the env's default (the config states it); tuples and lists are one value
    recorded = dict(configured, control_freq=int(configured["control_freq"]))
    recorded.pop("force_limit_window_s")
    recorded.pop("button_x_range")  # the env's default is the tuple (-0.05, 0.08), the config's the list
    assert env_setting_differences("buttons", recorded, configured) == {}
    # mappings differ key by key, named as Hydra overrides name them
    noisy = dict(configured, wrench_noise={**configured["wrench_noise"], "force_white_std": 0.3})
    assert env_setting_differences("buttons", noisy, configured) == {
        "wrench_noise.force_white_std": (0.3, configured["wrench_noise"]["force_white_std"])}


def test_what_the_evaluation_sets_itself_is_not_compared_and_the_painting_only_for_images():
    configured = task_env_and_expert_kwargs("buttons")[0]
    shown = dict(configured, render=True, cameras=["head"], camera_height=32, camera_width=32, horizon_s=5.0,
                 targets=[2], render_geoms="visual" if configured.get("render_geoms") != "visual" else "collision")
    assert env_setting_differences("buttons", shown, configured) == {}
    assert list(env_setting_differences("buttons", shown, configured, images=True)) == ["render_geoms"]
