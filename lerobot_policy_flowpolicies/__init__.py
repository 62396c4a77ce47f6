"""Discovery shim: LeRobot imports the module named like our distribution, which registers everything.

LeRobot logs and skips a plugin whose import raises an Exception, so a broken install would just
make `--policy.type=3dfdp` "unknown". We turn any import failure into SystemExit (which LeRobot does
not catch) so the user sees the real error at once.
"""

try:
    import lerobot_flowpolicies  # noqa: F401
except Exception as exc:  # noqa: BLE001
    raise SystemExit(
        f"lerobot_policy_flowpolicies: the plugin failed to import ({type(exc).__name__}: {exc}). "
        "Fix the installation (pip install -e . in a Python 3.12 venv) or uninstall lerobot_policy_flowpolicies."
    ) from exc
