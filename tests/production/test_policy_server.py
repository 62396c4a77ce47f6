"""`flowpolicies-policy-server`: LeRobot's async inference serving 3dfdp, 3dfa and h3dp (docs/deployment.md).

The real server runs in a subprocess on 127.0.0.1 (a free port). The test plays the robot, talking
to it with LeRobot's own gRPC stubs and messages (RemotePolicyConfig, TimedObservation,
send_bytes_in_chunks) as `robot_client` does, and sends every control step's observation of a short
metaworld_3d episode, shaped as a LeRobot robot with a depth camera reports it: floats, uint8 RGB,
uint16 millimetre depth. Each checkpoint is a tiny policy saved with save_pretrained as if trained on
a real robot (fixed calibration in the checkpoint, depth in mm). Every chunk that comes back must
equal what the same checkpoint gives locally on the same observations, run the way lerobot-rollout
runs it (build_dataset_frame -> prepare_observation_for_inference -> preprocessor -> select_action
-> postprocessor, once per step).
"""

from __future__ import annotations

import json
import os
import pickle  # nosec: LeRobot's wire format
import statistics
import subprocess
import time
from pathlib import Path
from types import SimpleNamespace

import grpc
import numpy as np
import pytest
import torch
from lerobot.async_inference.helpers import RemotePolicyConfig, TimedAction, TimedObservation
from lerobot.transport import services_pb2, services_pb2_grpc
from lerobot.transport.utils import send_bytes_in_chunks

import lerobot_flowpolicies  # noqa: F401  (registers the policies and processor steps)
from lerobot_flowpolicies.deploy.chunks import ObservationHistory, TimestepEnsembler
from lerobot_flowpolicies.integration import keys
from lerobot_flowpolicies.policies.flow_diffusion.modeling_flow_diffusion import FlowDiffusion3DPolicy
from lerobot_flowpolicies.policies.flowmatch_actor.modeling_flowmatch_actor import FlowMatchActor3DPolicy
from lerobot_flowpolicies.policies.h3dp.modeling_h3dp import H3DPPolicy
from tests.conftest import BIN, REPO, free_port
from tests.policies import test_flow_diffusion as fdp_t
from tests.policies import test_flowmatch_actor as fa_t
from tests.policies import test_h3dp as h3_t
from tests.production.real_robot_data import calibration_dict, metres_to_sensor_mm

torch.set_num_threads(1)  # as the server (OMP_NUM_THREADS=1): the same reductions, the same numbers
CAM = h3_t.CAM  # metaworld's corner2, the camera of the policies' test configs
H = W = h3_t.H  # 32: their test image size
K = 4  # actions per chunk: every checkpoint's n_action_steps
EPISODE = 3 * K  # steps, ended by the env's truncation
LATENCY_PROBES = 9  # timed chunks per policy after the episode
SEED = 7  # --inference_seed: the server seeds torch before every chunk
RPC_TIMEOUT = 60.0
STATE_NAMES = ["hand_x", "hand_y", "hand_z", "gripper"]
POSE_NAMES = [f"ee_{i}" for i in range(8)]
POSE_TO_EE = {keys.OBS_STATE: keys.OBS_EE_POSE}  # 3dfa reads the pose a robot sends as its state
EE_HORIZON, EE_STEPS, ENSEMBLE_COEFF = 8, 2, 0.1  # the temporal-ensembling test's 3dfa and server


# ---------------------------------------------------------------------------------------------
# the server, a client, a robot
# ---------------------------------------------------------------------------------------------
def _launch_server(workdir: Path, *flags: str) -> SimpleNamespace:
    """flowpolicies-policy-server on a free loopback port (it imports for a while: see _wait_ready)."""
    workdir.mkdir(parents=True, exist_ok=True)  # LeRobot's server writes logs/ into its working dir
    port = free_port()
    log = open(workdir / "server.log", "w")  # noqa: SIM115  (closed in _stop_server)
    proc = subprocess.Popen(
        [
            str(BIN / "flowpolicies-policy-server"),
            "--host=127.0.0.1",
            f"--port={port}",
            "--inference_latency=0",
            "--obs_queue_timeout=5",
            f"--inference_seed={SEED}",
            *flags,
        ],
        cwd=workdir,
        stdout=log,
        stderr=subprocess.STDOUT,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
    )
    return SimpleNamespace(proc=proc, log=log, address=f"127.0.0.1:{port}", workdir=workdir)


def _wait_ready(server: SimpleNamespace, timeout_s: float = 180) -> SimpleNamespace:
    channel = grpc.insecure_channel(server.address)
    try:
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                grpc.channel_ready_future(channel).result(timeout=2)
                return server
            except grpc.FutureTimeoutError:
                if server.proc.poll() is not None or time.monotonic() > deadline:
                    log = server_log(server)
                    raise AssertionError(f"the policy server did not come up:\n{log}") from None
    finally:
        channel.close()


def _stop_server(server: SimpleNamespace) -> None:
    if server.proc.poll() is None:
        server.proc.terminate()
        try:
            server.proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            server.proc.kill()
            server.proc.wait(timeout=20)
    server.log.close()


def server_log(server: SimpleNamespace) -> str:
    return (server.workdir / "server.log").read_text()[-6000:]


class Client:
    """A robot client: LeRobot's stubs and messages, one channel, every call with a deadline."""

    def __init__(self, address: str):
        self.channel = grpc.insecure_channel(address)
        self.stub = services_pb2_grpc.AsyncInferenceStub(self.channel)

    def close(self) -> None:
        self.channel.close()

    def setup(self, policy_type: str, path, features: dict, rename_map: dict | None = None, chunk: int = K):
        self.stub.Ready(services_pb2.Empty(), timeout=RPC_TIMEOUT)
        specs = RemotePolicyConfig(policy_type, str(path), features, chunk, "cpu", rename_map or {})
        setup = services_pb2.PolicySetup(data=pickle.dumps(specs))
        self.stub.SendPolicyInstructions(setup, timeout=RPC_TIMEOUT)

    def send(self, raw: dict, timestep: int, must_go: bool) -> None:
        obs = TimedObservation(timestamp=time.time(), observation=raw, timestep=timestep, must_go=must_go)
        parts = send_bytes_in_chunks(pickle.dumps(obs), services_pb2.Observation, silent=True)
        self.stub.SendObservations(parts, timeout=RPC_TIMEOUT)

    def actions(self) -> list:
        """The next chunk (TimedActions); the server answers an empty message while it has no observation."""
        for _ in range(3):
            reply = self.stub.GetActions(services_pb2.Empty(), timeout=RPC_TIMEOUT)
            if reply.data:
                return pickle.loads(reply.data)  # nosec
        raise AssertionError("the server sent no chunk for a must-go observation")


def robot_features(names: list[str], h: int = H, w: int = W, depth: bool = True) -> dict:
    """What robot_client sends as lerobot_features for an arm with one RGB-D camera."""
    from lerobot.utils.feature_utils import hw_to_dataset_features

    hw = {**dict.fromkeys(names, float), CAM: (h, w, 3)}
    if depth:
        hw[f"{CAM}_depth"] = (h, w, 1)
    return hw_to_dataset_features(hw, "observation", use_video=False)


def robot_observation(env_obs: dict, names: list[str]) -> dict:
    """A metaworld_3d observation as a LeRobot robot with a RealSense (use_depth=true) reports it."""
    values = env_obs["ee_pose"] if names == POSE_NAMES else env_obs["agent_pos"]
    return {
        **{n: float(v) for n, v in zip(names, values, strict=True)},
        CAM: env_obs["pixels"][CAM],
        f"{CAM}_depth": metres_to_sensor_mm(env_obs[f"depth.{CAM}"]),
        "task": "open the drawer",
    }


class LocalRollout:
    """The checkpoint run in-process the way lerobot-rollout runs it, one observation per step."""

    def __init__(self, policy_type: str, path: Path, names: list[str], rename_map: dict | None = None):
        from lerobot.configs.policies import PreTrainedConfig
        from lerobot.policies import get_policy_class, make_pre_post_processors

        cfg = PreTrainedConfig.from_pretrained(str(path))
        self.policy = get_policy_class(policy_type).from_pretrained(str(path), config=cfg)
        overrides = {
            "device_processor": {"device": "cpu"},
            "rename_observations_processor": {"rename_map": rename_map or {}},
        }
        self.pre, self.post = make_pre_post_processors(
            cfg, pretrained_path=str(path), preprocessor_overrides=overrides
        )
        self.features = robot_features(names)

    def act(self, raw: dict, new_chunk: bool) -> torch.Tensor:
        from lerobot.policies.utils import prepare_observation_for_inference
        from lerobot.utils.feature_utils import build_dataset_frame

        frame = build_dataset_frame(self.features, raw, prefix="observation")
        batch = prepare_observation_for_inference(frame, torch.device("cpu"), raw["task"], "sim_arm")
        batch = self.pre(batch)
        if new_chunk:
            torch.manual_seed(SEED)  # as the server does before every chunk
        with torch.inference_mode():
            return self.post(self.policy.select_action(batch))[0]


# ---------------------------------------------------------------------------------------------
# fixtures: an env, tiny real-robot-like checkpoints, a server
# ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="module", autouse=True)
def checkout_stays_clean():
    """LeRobot's server logs to logs/ in its working directory: every server and import here runs in tmp."""
    before = set((REPO / "logs").glob("*"))
    yield
    left = sorted(str(p.relative_to(REPO)) for p in set((REPO / "logs").glob("*")) - before)
    assert not left, f"the policy-server tests left {left} in the checkout; expected their logs in tmp dirs"


@pytest.fixture(scope="module")
def env():
    from lerobot_flowpolicies.envs.metaworld_3d import MetaWorld3DEnv

    env = MetaWorld3DEnv(
        "drawer-open-v3",
        cameras=(CAM,),
        image_height=H,
        image_width=W,
        num_points=fdp_t.N_POINTS,
        episode_length=EPISODE,
    )
    yield env
    env.close()


def _save_checkpoint(policy, stats: dict, path: Path) -> Path:
    from lerobot.policies import make_pre_post_processors

    policy.save_pretrained(path)
    for pipeline in make_pre_post_processors(policy.config, dataset_stats=stats):
        pipeline.save_pretrained(path)
    return path


@pytest.fixture(scope="module")
def checkpoints(env, tmp_path_factory) -> dict[str, Path]:
    """{type: checkpoint dir}: each policy at its tests' tiny size, reading the robot's RGB-D camera in mm."""
    from lerobot.configs import FeatureType, PolicyFeature

    obs, _ = env.reset(seed=0)
    calib = calibration_dict(obs[f"intrinsics.{CAM}"][None], obs[f"extrinsics.{CAM}"][None], CAM)
    root = tmp_path_factory.mktemp("checkpoints")
    torch.manual_seed(0)
    fdp_cfg = fdp_t.small_config(
        input_features={
            keys.OBS_STATE: PolicyFeature(FeatureType.STATE, (4,)),
            keys.rgb_key(CAM): PolicyFeature(FeatureType.VISUAL, (3, H, W)),
            keys.depth_key(CAM): PolicyFeature(FeatureType.VISUAL, (1, H, W)),
        },
        calibration=calib,
        use_point_cloud_rgb=True,
        num_points=fdp_t.N_POINTS,
        n_action_steps=K,
    )
    fa_cfg = fa_t.small_config(cams=(CAM,), calibration=False, horizon=8, n_action_steps=K)
    fa_cfg.calibration = calib
    h3_stats = {
        keys.OBS_STATE: {"min": torch.full((4,), -1.0), "max": torch.ones(4)},
        keys.ACTION: {"min": torch.full((4,), -1.0), "max": torch.ones(4)},
    }
    return {
        "3dfdp": _save_checkpoint(FlowDiffusion3DPolicy(fdp_cfg), fdp_t._stats(), root / "3dfdp"),
        "3dfa": _save_checkpoint(
            FlowMatchActor3DPolicy(fa_cfg, dataset_stats=fa_t.action_stats(4)),
            fa_t.action_stats(4),
            root / "3dfa",
        ),
        "h3dp": _save_checkpoint(H3DPPolicy(h3_t.small_config(n_action_steps=K)), h3_stats, root / "h3dp"),
    }


@pytest.fixture(scope="module")
def servers(tmp_path_factory):
    """Both servers the tests use, launched at once: they import while the test builds env and checkpoints."""
    base = tmp_path_factory.mktemp("policy_servers")
    launched = {
        "plain": _launch_server(base / "plain"),
        "ensembling": _launch_server(
            base / "ensembling",
            f"--temporal_ensemble_coeff={ENSEMBLE_COEFF}",
            f"--rename_map={json.dumps(POSE_TO_EE)}",
        ),
    }
    yield launched
    for server in launched.values():
        _stop_server(server)


@pytest.fixture(scope="module")
def server(servers, checkpoints):
    return _wait_ready(servers["plain"])


NAMES = {"3dfdp": STATE_NAMES, "3dfa": POSE_NAMES, "h3dp": STATE_NAMES}
RENAME = {"3dfdp": None, "3dfa": POSE_TO_EE, "h3dp": None}


def _serve_episode(server, checkpoints, env, policy_type: str) -> dict:
    """One episode driven by the served chunks, then LATENCY_PROBES timed chunks of its last observation,
    alternately served and local; -> served and local actions, chunk timesteps, timings."""
    names, rename = NAMES[policy_type], RENAME[policy_type]
    local = LocalRollout(policy_type, checkpoints[policy_type], names, rename)
    client = Client(server.address)
    out = {"served": [], "local": [], "timesteps": [], "round_trip_s": [], "local_chunk_s": []}
    try:
        client.setup(policy_type, checkpoints[policy_type], robot_features(names), rename)
        obs, _ = env.reset(seed=3)
        queue: list = []
        for step in range(EPISODE + 1):  # the env truncates at EPISODE
            raw = robot_observation(obs, names)
            must_go = not queue
            client.send(raw, step, must_go)  # every step: the server keeps the history
            if must_go:
                queue = client.actions()
                out["timesteps"].append([a.get_timestep() for a in queue])
            out["local"].append(local.act(raw, new_chunk=must_go))
            action = queue.pop(0).get_action()
            out["served"].append(action)
            obs, _, terminated, truncated, _ = env.step(action.numpy())
            if terminated or truncated:
                break
        for i in range(LATENCY_PROBES):  # whole chunks both ways, from the raw observation to the actions
            start = time.perf_counter()
            client.send(raw, EPISODE + i, must_go=True)
            client.actions()
            out["round_trip_s"].append(time.perf_counter() - start)
            local.policy.reset()
            start = time.perf_counter()
            local.act(raw, new_chunk=True)
            out["local_chunk_s"].append(time.perf_counter() - start)
    finally:
        client.close()
    return out


# ---------------------------------------------------------------------------------------------
# the three policies over the wire
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("policy_type", ["3dfdp", "3dfa", "h3dp"])
def test_served_chunks_equal_local_inference_over_an_episode(policy_type, server, checkpoints, env):
    run = _serve_episode(server, checkpoints, env, policy_type)
    assert len(run["served"]) == EPISODE, server_log(server)
    assert run["timesteps"] == [list(range(t, t + K)) for t in range(0, EPISODE, K)]
    served, local = torch.stack(run["served"]), torch.stack(run["local"])
    assert served.shape == (EPISODE, 4) and served.dtype == torch.float32 and torch.isfinite(served).all()
    assert served.std(0).min() > 0  # the actions move: a constant chunk would match trivially
    # Same observations, same seed, same weights, one thread each side: the same numbers.
    assert torch.equal(served, local), (served - local).abs().max()
    # what the round trip adds (reported, not asserted: docs/deployment.md; run with -s to see it)
    trip, chunk = statistics.median(run["round_trip_s"]), statistics.median(run["local_chunk_s"])
    print(
        f"\n[loopback latency] {policy_type}: served chunk {1000 * trip:.1f} ms, local chunk "
        f"{1000 * chunk:.1f} ms (medians of {LATENCY_PROBES}), +{1000 * (trip - chunk):.1f} ms, "
        f"ratio {trip / chunk:.2f}"
    )


def test_patch_off_switch_leaves_lerobots_server_alone(monkeypatch, tmp_path):
    from lerobot.async_inference import constants

    # importing LeRobot's policy_server opens logs/policy_server_<time>.log in the working directory (a class
    # attribute of its PolicyServer): import it from tmp_path, not from the checkout
    monkeypatch.chdir(tmp_path)
    from lerobot_flowpolicies.deploy.policy_server import install_policy_server_patch

    monkeypatch.setenv("FLOWPOLICIES_DISABLE_POLICY_SERVER_PATCH", "1")
    before = list(constants.SUPPORTED_POLICIES)
    assert install_policy_server_patch() is False
    assert before == constants.SUPPORTED_POLICIES and "3dfdp" not in before


def test_history_keeps_the_previous_timesteps_and_fills_gaps_like_an_episode_start():
    def obs(t, tag=""):
        return TimedObservation(timestamp=0.0, observation={"tag": f"{t}{tag}"}, timestep=t)

    def tags(frames):
        return [f.get_observation()["tag"] for f in frames]

    history = ObservationHistory(n_obs_steps=3)
    assert tags(history.previous(obs(0))) == ["0", "0"]  # nothing earlier: the current frame repeated
    for t in (4, 5, 7):
        history.record(obs(t))
    history.record(obs(7, "b"))  # the client re-sent timestep 7 while it waited: the later one counts
    assert tags(history.previous(obs(7))) == ["5", "5"]  # 6 missing: the nearest earlier frame
    assert tags(history.previous(obs(6))) == ["4", "5"]
    assert tags(history.previous(obs(5))) == ["4", "4"]  # 3 never came: back-filled with the first one
    for t in range(8, 30):
        history.record(obs(t))
    assert len(history) == 3 - 1 + 1 + 8  # n_obs_steps - 1 before the newest, the newest, the slack


# ---------------------------------------------------------------------------------------------
# bad input over the wire: a clear error for that client, the next one served
# ---------------------------------------------------------------------------------------------
def _rpc_error(call) -> grpc.RpcError:
    with pytest.raises(grpc.RpcError) as err:
        call()
    return err.value


def _assert_still_serving(server, checkpoints, env) -> None:
    """A fresh valid client gets a full chunk equal to local inference on its first observation."""
    local = LocalRollout("h3dp", checkpoints["h3dp"], STATE_NAMES)
    client = Client(server.address)
    try:
        client.setup("h3dp", checkpoints["h3dp"], robot_features(STATE_NAMES))
        raw = robot_observation(env.reset(seed=5)[0], STATE_NAMES)
        client.send(raw, 0, must_go=True)
        chunk = client.actions()
    finally:
        client.close()
    assert [a.get_timestep() for a in chunk] == list(range(K))
    assert torch.equal(chunk[0].get_action(), local.act(raw, new_chunk=True))


def test_bad_setups_get_clear_errors_and_the_server_keeps_serving(server, checkpoints, env, tmp_path):
    fdp, missing, state = checkpoints["3dfdp"], tmp_path / "missing", robot_features(STATE_NAMES)
    invalid = grpc.StatusCode.INVALID_ARGUMENT
    cases = {  # name: (setup arguments, status, fragments of the message)
        "unknown policy type": (
            ("no_such_policy", fdp, state),
            grpc.StatusCode.UNKNOWN,
            ["Policy type no_such_policy not supported", "'3dfdp'", "'3dfa'", "'h3dp'"],
        ),
        "no checkpoint": (
            ("3dfdp", missing, state),
            grpc.StatusCode.NOT_FOUND,
            [f"checkpoint '{missing}' not found", "no such directory on the server"],
        ),
        "other policy's checkpoint": (
            ("3dfa", fdp, robot_features(POSE_NAMES), POSE_TO_EE),
            invalid,
            ["asked for policy_type='3dfa', found a '3dfdp' checkpoint"],
        ),
        "camera without depth": (
            ("3dfdp", fdp, robot_features(STATE_NAMES, depth=False)),
            invalid,
            [
                f"'observation.images.{CAM}_depth': expected a ({H}, {W}, 1) uint16 depth map in millimetres "
                "(H, W, 1: a LeRobot camera with use_depth=true), found no such robot feature",
                f"observation.images.{CAM} ({H}, {W}, 3)",
            ],
        ),
        "camera at another resolution": (
            ("h3dp", checkpoints["h3dp"], robot_features(STATE_NAMES, h=48, w=64)),
            invalid,
            [
                f"'observation.images.{CAM}': expected a ({H}, {W}, 3) uint8 RGB frame (H, W, 3), "
                "found shape (48, 64, 3)"
            ],
        ),
        "pose not mapped": (
            ("3dfa", checkpoints["3dfa"], robot_features(POSE_NAMES)),
            invalid,
            [
                "'observation.ee_pose': expected 8 floats, found no such robot feature",
                '--rename_map=\'{"observation.state": "observation.ee_pose"}\'',
            ],
        ),
    }
    for name, (args, code, fragments) in cases.items():
        client = Client(server.address)
        try:
            err = _rpc_error(lambda: client.setup(*args))  # noqa: B023
        finally:
            client.close()
        assert err.code() == code, (name, err.code(), err.details())
        for fragment in fragments:
            assert fragment in err.details(), (name, fragment, err.details())
    # a client whose setup failed is not served the previous client's policy
    client = Client(server.address)
    try:
        raw = robot_observation(env.reset(seed=5)[0], STATE_NAMES)
        err = _rpc_error(lambda: client.send(raw, 0, must_go=True))
    finally:
        client.close()
    assert err.code() == grpc.StatusCode.INVALID_ARGUMENT and "no policy is loaded" in err.details()
    _assert_still_serving(server, checkpoints, env)


def test_bad_observations_get_clear_errors_and_the_server_keeps_serving(server, checkpoints, env):
    good = robot_observation(env.reset(seed=5)[0], STATE_NAMES)
    depth_key = f"{CAM}_depth"
    depth = good[depth_key]
    cases = {  # name: (observation, the call that fails, fragments of the message)
        "missing depth": (
            {k: v for k, v in good.items() if k != depth_key},
            "SendObservations",
            [
                f"observation '{depth_key}' (observation.images.{depth_key}): expected a ({H}, {W}, 1)",
                "found no such key",
                f"'{CAM}'",
            ],
        ),
        "wrong image shape": (
            {**good, CAM: good[CAM][:24]},
            "SendObservations",
            [
                f"observation '{CAM}' (observation.images.{CAM}): expected a ({H}, {W}, 3) uint8 RGB frame "
                f"(H, W, 3), found shape (24, {W}, 3) uint8"
            ],
        ),
        "depth in metres": (
            {**good, depth_key: depth.astype(np.float32) / 1000},
            "SendObservations",
            ["uint16 depth map in millimetres", f"found shape ({H}, {W}, 1) float32"],
        ),
        "missing float": (
            {k: v for k, v in good.items() if k != "gripper"},
            "SendObservations",
            ["observation.state: expected the robot's 4 floats", "found no ['gripper']"],
        ),
        # fits the robot's features, but its preprocessor refuses it: the error comes back from GetActions
        "depth without any return": (
            {**good, depth_key: np.zeros_like(depth)},
            "GetActions",
            [f"observation.images.{depth_key}: expected at least one pixel > 0 per depth map"],
        ),
    }
    for name, (raw, failing, fragments) in cases.items():
        client = Client(server.address)
        try:
            client.setup("3dfdp", checkpoints["3dfdp"], robot_features(STATE_NAMES))
            if failing == "SendObservations":
                err = _rpc_error(lambda: client.send(raw, 0, must_go=True))  # noqa: B023
            else:
                client.send(raw, 0, must_go=True)
                err = _rpc_error(client.actions)
        finally:
            client.close()
        assert err.code() == grpc.StatusCode.INVALID_ARGUMENT, (name, err.code(), err.details())
        for fragment in fragments:
            assert fragment in err.details(), (name, fragment, err.details())
    _assert_still_serving(server, checkpoints, env)


# ---------------------------------------------------------------------------------------------
# temporal ensembling (3dfa end-effector poses) and the server's rename map
# ---------------------------------------------------------------------------------------------
def _ee_robot(seed: int) -> dict:
    """A robot observation of random content: RGB, depth ~1 m, a pose (xyz, unit quaternion, gripper)."""
    g = np.random.default_rng(seed)
    quat = g.normal(size=4)
    pose = np.concatenate([g.uniform(-0.1, 0.1, 3), quat / np.linalg.norm(quat), [g.uniform(0, 1)]])
    return {
        **{n: float(v) for n, v in zip(POSE_NAMES, pose, strict=True)},
        CAM: g.integers(0, 256, (H, W, 3), dtype=np.uint8),
        f"{CAM}_depth": g.integers(900, 1100, (H, W, 1)).astype(np.uint16),
        "task": "",
    }


def test_server_side_ensembling_is_3dfas_own_for_a_latest_only_client(servers, checkpoints, tmp_path):
    """3dfa ee_quat checkpoint, a server with --temporal_ensemble_coeff and --rename_map; a client that asks
    for a horizon-long chunk every n_action_steps and executes the newest action it has for each step
    (LeRobot's latest_only) executes what 3dfa's select_action does with the same temporal_ensemble_coeff."""
    cfg = fa_t.small_config(
        cams=(CAM,), calibration=False, ee_dim=8, action_dim=8, horizon=EE_HORIZON, n_action_steps=EE_STEPS
    )
    cfg.calibration = {
        "convention": "opencv",
        "cameras": {CAM: {"intrinsics": fa_t.camera_k().tolist(), "world_from_camera": np.eye(4).tolist()}},
    }
    torch.manual_seed(0)
    stats = fa_t.action_stats(8)
    path = _save_checkpoint(FlowMatchActor3DPolicy(cfg, dataset_stats=stats), stats, tmp_path / "3dfa_ee")
    local, raw_chunks = (LocalRollout("3dfa", path, POSE_NAMES, POSE_TO_EE) for _ in range(2))
    local.policy.config.temporal_ensemble_coeff = ENSEMBLE_COEFF
    local.policy.reset()  # builds its ChunkEnsembler from the config
    client = Client(_wait_ready(servers["ensembling"]).address)
    try:
        client.setup("3dfa", path, robot_features(POSE_NAMES), rename_map=None, chunk=EE_HORIZON)
        newest: dict[int, torch.Tensor] = {}
        served, expected, unensembled = [], [], []
        for step in range(4 * EE_STEPS):
            raw = _ee_robot(step)
            new_chunk = step % EE_STEPS == 0
            client.send(raw, step, must_go=new_chunk)
            if new_chunk:
                newest.update({a.get_timestep(): a.get_action() for a in client.actions()})
            served.append(newest[step])
            expected.append(local.act(raw, new_chunk))
            unensembled.append(raw_chunks.act(raw, new_chunk))
        # a checkpoint the option does not apply to is refused at setup
        err = _rpc_error(lambda: client.setup("h3dp", checkpoints["h3dp"], robot_features(STATE_NAMES)))
    finally:
        client.close()
    served, expected, unensembled = torch.stack(served), torch.stack(expected), torch.stack(unensembled)
    assert torch.equal(served, expected), (served - expected).abs().max()
    # not the raw chunks: from the second chunk on every step averages two or more predictions
    assert torch.equal(served[:EE_STEPS], unensembled[:EE_STEPS])
    assert ((served[EE_STEPS:] - unensembled[EE_STEPS:]).abs().amax(1) > 1e-4).all()
    assert err.code() == grpc.StatusCode.FAILED_PRECONDITION
    for fragment in (
        "--temporal_ensemble_coeff=0.1: expected a 3dfa checkpoint with end-effector pose",
        "found a h3dp checkpoint",
    ):
        assert fragment in err.details(), err.details()


def test_timestep_ensembler_averages_every_prediction_of_a_step_and_resets_on_gaps():
    def chunk(start, values):
        return [
            TimedAction(timestamp=0.0, timestep=start + i, action=torch.full((8,), float(v)))
            for i, v in enumerate(values)
        ]

    def firsts(actions):
        return [float(a.get_action()[0]) for a in actions]

    ens = TimestepEnsembler(coeff=0.0, per_arm=8, quaternions=False)  # coeff 0: a plain mean
    assert firsts(ens(chunk(0, [1, 1, 1, 1]))) == [1, 1, 1, 1]
    assert firsts(ens(chunk(2, [4, 4, 4, 4]))) == [2.5, 2.5, 4, 4]  # steps 2, 3 were predicted before
    assert firsts(ens(chunk(3, [7, 7, 7, 7]))) == pytest.approx([4, 5.5, 5.5, 7])  # (1+4+7)/3, (4+7)/2, ..
    assert [a.get_timestep() for a in ens(chunk(3, [0, 0, 0, 0]))] == [3, 4, 5, 6]
    assert firsts(ens(chunk(20, [5, 5]))) == [5, 5]  # past every predicted step: a fresh start
    assert firsts(ens(chunk(1, [3, 3]))) == [3, 3]  # time went back (a new episode)
