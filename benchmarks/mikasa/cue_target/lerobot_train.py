"""lerobot-train with ``--policy.type=memoryvla_cue_target`` registered:
``python -m benchmarks.mikasa.cue_target.lerobot_train ARGS`` takes lerobot-train's arguments."""

from lerobot.scripts.lerobot_train import main

from benchmarks.mikasa.cue_target import configuration_cue_target  # noqa: F401  (registers the type)

if __name__ == "__main__":
    main()
