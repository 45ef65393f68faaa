"""bridge.py + protocol.py run as plain scripts on the robot: Python 3.10 syntax, only pyzmq needed."""

from __future__ import annotations

import ast
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from lerobot_fbwm.robot import bridge

ROBOT_FILES = [Path(bridge.__file__), Path(bridge.__file__).with_name("protocol.py")]

# A meta-path hook that makes everything the robot does not have unimportable.
BLOCKER = """
import sys
BLOCKED = ("torch", "lerobot", "lerobot_fbwm", "lerobot_policy_fbwm", "mujoco", "numpy", "PIL", "cv2", "rclpy", "rospy")
class Block:
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in BLOCKED:
            raise ModuleNotFoundError(f"No module named {name!r} (blocked: not on the robot)")
sys.meta_path.insert(0, Block())
"""


@pytest.mark.parametrize("path", ROBOT_FILES, ids=lambda p: p.name)
def test_robot_files_parse_as_python_3_10(path):
    ast.parse(path.read_text(), filename=str(path), feature_version=(3, 10))


@pytest.fixture
def robot_copy(tmp_path) -> Path:
    """The two files copied to a bare directory, as they would be on the robot."""
    for path in ROBOT_FILES:
        shutil.copy(path, tmp_path / path.name)
    return tmp_path


def _run(code: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-I", "-c", BLOCKER + code], cwd=cwd, capture_output=True, text=True, timeout=60
    )


def test_bridge_imports_and_parses_without_torch_lerobot_numpy_or_ros(robot_copy):
    code = f"""
sys.path.insert(0, {str(robot_copy)!r})
import bridge
assert bridge.P.__name__ == "protocol", bridge.P.__name__
args = bridge.build_parser().parse_args(["--backend=ros1", "--mode=passthrough", "--camera", "head=/cam/compressed"])
print(args.backend, args.mode, bridge._camera_topics(args.camera))
try:
    bridge.Ros2Adapter()
except ImportError as e:
    print("ros2:", e)
print(sorted(m for m in sys.modules if m.split(".")[0] in BLOCKED))
"""
    result = _run(code, robot_copy)
    assert result.returncode == 0, result.stderr
    lines = result.stdout.splitlines()
    assert lines[0] == "ros1 passthrough {'head': '/cam/compressed'}"
    assert "source /opt/ros/humble/setup.bash" in lines[1]
    assert lines[2] == "[]"


def test_bridge_script_help_runs_standalone(robot_copy, tmp_path_factory):
    # `python3 bridge.py --help` exactly as on the robot, with the blocker installed via sitecustomize.
    hook = tmp_path_factory.mktemp("hook")
    (hook / "sitecustomize.py").write_text(BLOCKER)
    env = {"PYTHONPATH": str(hook), "PATH": "/usr/bin:/bin"}
    result = subprocess.run(
        [sys.executable, "bridge.py", "--help"],
        cwd=robot_copy,
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode == 0, result.stderr
    assert "--backend {ros2,ros1,sim}" in result.stdout and "--mode {command,passthrough}" in result.stdout


def test_sim_backend_lives_outside_the_robot_files(robot_copy):
    # bridge.py on the robot has no sim backend; asking for it names what to install.
    assert "class SimBackend" not in Path(bridge.__file__).read_text()
    code = f"""
sys.path.insert(0, {str(robot_copy)!r})
import bridge
try:
    bridge.make_backend(bridge.build_parser().parse_args(["--backend=sim"]))
except ImportError as e:
    print(e)
"""
    result = _run(code, robot_copy)
    assert result.returncode == 0, result.stderr
    assert "--backend=sim needs the lerobot_fbwm package" in result.stdout


def test_plain_script_bridge_serves_the_sim_backend(tmp_path):
    # `python bridge.py --backend=sim` (as lerobot_fbwm.robot.loopback runs it) finds sim_backend.py.
    from lerobot_fbwm.robot import protocol as P
    from lerobot_fbwm.robot.loopback import SimBridgeProcess

    with SimBridgeProcess("--no-cameras", log_path=tmp_path / "bridge.log") as sim_bridge:
        report = bridge.check_bridge(
            "127.0.0.1", sim_bridge.state_port, sim_bridge.cmd_port, P.MODE_COMMAND, seconds=0.5
        )
    assert report["welcome"]["backend"] == "sim" and report["welcome"]["cameras"] == []
    assert len(report["last_state"]["q"]) == P.N_ARM_JOINTS


def test_key_tool_and_bind_check_run_standalone(robot_copy, tmp_path_factory):
    # `python3 bridge.py keys --out DIR` and the loopback-unless-keys check on the robot: pyzmq only.
    hook = tmp_path_factory.mktemp("hook")
    (hook / "sitecustomize.py").write_text(BLOCKER)
    env = {"PYTHONPATH": str(hook), "PATH": "/usr/bin:/bin"}
    out = tmp_path_factory.mktemp("keys")

    def run(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run(
            [sys.executable, "bridge.py", *args],
            cwd=robot_copy,
            env=env,
            capture_output=True,
            text=True,
            timeout=60,
        )

    made = run("keys", "--out", str(out))
    assert made.returncode == 0, made.stderr
    assert (out / "robot" / "server.key_secret").is_file() and (out / "pc" / "client.key_secret").is_file()
    refused = run("--backend=ros2", "--bind=0.0.0.0")
    assert refused.returncode == 2 and "refusing to bind '0.0.0.0'" in refused.stderr, refused.stderr
    # With keys, the arguments pass the check and the bridge goes on to start ROS (absent here).
    keyed = run(
        "--backend=ros2",
        "--bind=0.0.0.0",
        f"--server-key={out / 'robot' / 'server.key_secret'}",
        f"--allowed-clients={out / 'robot' / 'allowed_clients'}",
    )
    assert keyed.returncode != 0 and "source /opt/ros/humble/setup.bash" in keyed.stderr, keyed.stderr
