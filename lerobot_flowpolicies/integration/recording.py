"""The file ``flowpolicies-record`` leaves in a dataset, and the env config it names.

It sits with the LeRobot glue, below the recorder (``data/record.py``), because the model card
(``pretrained.py``) reads it too: a card for a policy trained on a recording says which env to evaluate in.
"""

from lerobot.envs.configs import EnvConfig

RECORDING_META = "meta/flowpolicies_recording.json"


def env_config_from_recording(meta: dict) -> EnvConfig:
    """The env config that recorded ``meta``; fields this version no longer has are dropped."""
    cls = EnvConfig.get_choice_class(meta["env"])
    fields = {k: v for k, v in meta["env_config"].items() if k in cls.__dataclass_fields__}
    return cls(**fields)
