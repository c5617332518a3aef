"""The data's shapes, one home for every layer: the envs produce them, the files store them, the policy
reads and writes them (fmvla.data.store checks files against them)."""

ARMS = ("right", "left")  # the order of per-arm blocks everywhere (actions, eef_pose, wrench channels)
ACTION_DIM = 14  # per arm [dx, dy, dz, drx, dry, drz, gripper], right arm first
JOINT_STATE_DIM = 16  # per arm 7 joint angles + 1 gripper opening
WRENCH_DIM = 6  # per arm [fx, fy, fz, mx, my, mz]
EEF_POSE_DIM = 14  # per arm [pos(3), quat xyzw(4)] (robosuite's order; MuJoCo body quats, as in object states, are wxyz)
POS_SCALE = 0.05  # m of OSC goal displacement per unit of a position action (robosuite OSC_POSE's output range)
ROT_SCALE = 0.5  # rad per unit of a rotation action
ACTION_POS_DIMS = (slice(0, 3), slice(7, 10))  # each arm's position part of an action, right arm first
ACTION_GRIPPER_DIMS = (6, 13)  # each arm's gripper command in an action (and in every goal-chunk row), right arm first

# Per-value names, in the layouts above (LeRobot's `names`, plots, error messages).
_ARM_ACTION = ("dx", "dy", "dz", "drx", "dry", "drz", "gripper")
_ARM_JOINTS = tuple(f"joint{i}" for i in range(1, 8)) + ("gripper_opening",)
_ARM_WRENCH = ("fx", "fy", "fz", "mx", "my", "mz")
_ARM_POSE = ("x", "y", "z", "qx", "qy", "qz", "qw")
ACTION_NAMES = tuple(f"{arm}_{n}" for arm in ARMS for n in _ARM_ACTION)
JOINT_STATE_NAMES = tuple(f"{arm}_{n}" for arm in ARMS for n in _ARM_JOINTS)
WRENCH_NAMES = tuple(f"{arm}_{n}" for arm in ARMS for n in _ARM_WRENCH)  # both wrists: right_fx ... left_mz
EEF_POSE_NAMES = tuple(f"{arm}_{n}" for arm in ARMS for n in _ARM_POSE)
assert (len(ACTION_NAMES), len(JOINT_STATE_NAMES), len(WRENCH_NAMES), len(EEF_POSE_NAMES)) == (
    ACTION_DIM, JOINT_STATE_DIM, len(ARMS) * WRENCH_DIM, EEF_POSE_DIM)
