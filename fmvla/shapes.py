"""The data's shapes, one home for every layer: the envs produce them, the files store them, the policy
reads and writes them (fmvla.data.store checks files against them)."""

ARMS = ("right", "left")  # the order of per-arm blocks everywhere (actions, eef_pose, wrench channels)
ACTION_DIM = 14  # per arm [dx, dy, dz, drx, dry, drz, gripper], right arm first
JOINT_STATE_DIM = 16  # per arm 7 joint angles + 1 gripper opening
WRENCH_DIM = 6  # per arm [fx, fy, fz, mx, my, mz]
EEF_POSE_DIM = 14  # per arm [pos(3), quat wxyz(4)]
