"""The paper's reported success rates (%, RLBench: 25 test episodes, mean of 3 runs), keyed by our env ids."""

RLBENCH_ORDER = [
    "PhoneOnBase-v1",
    "StackWine-v1",
    "PutPlateInColoredDishRack-v1",
    "PutToiletRollOnStand-v1",
    "PlugChargerInPowerSupply-v1",
    "PutKnifeInKnifeBlock-v1",
]
SHORT_NAMES = {
    "PhoneOnBase-v1": "phone-on-base",
    "StackWine-v1": "stack-wine",
    "PutPlateInColoredDishRack-v1": "put-plate",
    "PutToiletRollOnStand-v1": "put-roll",
    "PlugChargerInPowerSupply-v1": "plug-charger",
    "PutKnifeInKnifeBlock-v1": "insert-knife",
}


def _row(*values):
    return dict(zip(RLBENCH_ORDER, values))


PAPER = {
    ("imagine", 1): _row(4.00, 2.67, 1.33, 2.78, 0.0, 0.0),
    ("imagine", 5): _row(78.67, 97.33, 0.0, 1.39, 24.00, 38.67),
    ("imagine", 10): _row(90.67, 97.33, 34.67, 23.61, 26.67, 42.67),
    ("expert", None): _row(98.67, 100.0, 74.6, 56.0, 72.0, 90.6),
}
# Tasks beyond RLBench (10 demos): the paper's success, and its oracle where it gives one.
PAPER_OTHER = {
    "MugTree-v1": dict(imagine=80.0),
    "PlugFlower-v1": dict(imagine=93.3),
    "PourBall-v1": dict(imagine=93.3),
    "StackThreeChairs-v1": dict(imagine=48.05, expert=88.0),
    "OpenMicrowave-v1": dict(imagine=69.33, expert=90.66),
}


def paper_success(env_id: str, policy: str, demos: int | None = 10) -> float | None:
    """The paper's success (%) for env_id, or None where it reports none."""
    key = (policy, None if policy == "expert" else demos)
    if env_id in PAPER.get(key, {}):
        return PAPER[key][env_id]
    return PAPER_OTHER.get(env_id, {}).get(policy)
