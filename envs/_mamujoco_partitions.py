"""Joint graphs and agent partitions of the multi-agent MuJoCo tasks (data only; `mamujoco.py` builds on it).

Nodes are the actuated hinge joints by their v5 XML names (addresses are looked up in the model by name); hyperedges
are cliques of joints, as in Gymnasium-Robotics' ``mamujoco_v1``, whose partitions keep its local action order; the
paper's extra ones (HalfCheetah 3x2, Walker2d 3x2, Ant 8x1, Humanoid 17x1) group actuators in actuator order."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Scenario:
    """One MuJoCo task's joint graph, the agents' joints per partition and what an agent observes by default."""

    edges: tuple[tuple[str, ...], ...]  # hyperedges: every joint in a tuple is one hop from the others in it
    partitions: dict[str, tuple[tuple[str, ...], ...]]  # agent_conf -> per agent its joints, in local action order
    depth0_categories: tuple[str, ...]  # observed for the agent's own joints; deeper joints show their qpos only
    global_qpos: tuple[int, ...]  # root qpos addresses every agent observes (not x, nor y for a free root)
    global_qvel: tuple[int, ...]  # root qvel addresses every agent observes
    bodies: dict[str, tuple[int, ...]] | None = None  # a joint's body ids for cinert, cvel, cfrc_ext (None: none)
    clip: tuple[tuple[str, float], ...] = ()  # categories v5 clips to [-bound, bound] (applied to data reads)

    @property
    def joints(self) -> tuple[str, ...]:  # all graph nodes (the actuated joints)
        return tuple(sorted({joint for edge in self.edges for joint in edge}))


_PLANAR_ROOT = {"global_qpos": (1, 2), "global_qvel": (0, 1, 2)}  # rootz, rooty; rootx, rootz, rooty
_FREE_ROOT = {"global_qpos": (2, 3, 4, 5, 6), "global_qvel": (0, 1, 2, 3, 4, 5)}  # z and orientation; 6-D velocity

HALF_CHEETAH = Scenario(
    edges=(("bfoot", "bshin"), ("bshin", "bthigh"), ("bthigh", "fthigh"), ("fthigh", "fshin"), ("fshin", "ffoot")),
    partitions={
        "2x3": (("bthigh", "bshin", "bfoot"), ("fthigh", "fshin", "ffoot")),
        "3x2": (("bthigh", "bshin"), ("bfoot", "fthigh"), ("fshin", "ffoot")),
        "6x1": (("bthigh",), ("bshin",), ("bfoot",), ("fthigh",), ("fshin",), ("ffoot",)),
    },
    depth0_categories=("qpos", "qvel"),
    **_PLANAR_ROOT,
)

HOPPER = Scenario(
    edges=(("foot_joint", "leg_joint"), ("leg_joint", "thigh_joint")),
    partitions={"3x1": (("thigh_joint",), ("leg_joint",), ("foot_joint",))},
    depth0_categories=("qpos", "qvel"),
    clip=(("qvel", 10.0),),
    **_PLANAR_ROOT,
)

WALKER2D = Scenario(
    edges=(
        ("foot_joint", "leg_joint"),
        ("leg_joint", "thigh_joint"),
        ("foot_left_joint", "leg_left_joint"),
        ("leg_left_joint", "thigh_left_joint"),
        ("thigh_joint", "thigh_left_joint"),
    ),
    partitions={
        "2x3": (("foot_joint", "leg_joint", "thigh_joint"), ("foot_left_joint", "leg_left_joint", "thigh_left_joint")),
        "3x2": (
            ("thigh_joint", "leg_joint"),
            ("foot_joint", "thigh_left_joint"),
            ("leg_left_joint", "foot_left_joint"),
        ),
    },
    depth0_categories=("qpos", "qvel"),
    # Walker2d-v5 clips every joint velocity in its observation to +-10; mamujoco_v1 1.4.2 does not in its local
    # observations. We clip, so that every obsk entry is an entry of the v5 observation (docs/envs/mamujoco.md).
    clip=(("qvel", 10.0),),
    **_PLANAR_ROOT,
)

# Ant bodies: 1 torso; legs front-left 2 (aux 3, foot 4), front-right 5 (6, 7), back 8 (9, 10), right-back 11 (12, 13).
ANT = Scenario(
    edges=(
        ("ankle_4", "hip_4"),
        ("ankle_1", "hip_1"),
        ("ankle_2", "hip_2"),
        ("ankle_3", "hip_3"),
        ("hip_4", "hip_1", "hip_2", "hip_3"),
    ),
    partitions={
        "2x4": (("hip_1", "ankle_1", "hip_2", "ankle_2"), ("hip_3", "ankle_3", "hip_4", "ankle_4")),
        "2x4d": (("hip_1", "ankle_1", "hip_4", "ankle_4"), ("hip_2", "ankle_2", "hip_3", "ankle_3")),
        "4x2": (("hip_1", "ankle_1"), ("hip_2", "ankle_2"), ("hip_3", "ankle_3"), ("hip_4", "ankle_4")),
        "8x1": tuple((joint,) for joint in "hip_4 ankle_4 hip_1 ankle_1 hip_2 ankle_2 hip_3 ankle_3".split()),
    },
    depth0_categories=("qpos", "qvel", "cfrc_ext"),
    bodies={
        "hip_1": (1, 2),
        "ankle_1": (2, 3, 4),
        "hip_2": (1, 5),
        "ankle_2": (5, 6, 7),
        "hip_3": (1, 8),
        "ankle_3": (8, 9, 10),
        "hip_4": (1, 11),
        "ankle_4": (11, 12, 13),
    },
    clip=(("cfrc_ext", 1.0),),  # Ant-v5's default contact_force_range
    **_FREE_ROOT,
)

# Humanoid bodies: 1 torso, 2 lwaist, 3 pelvis, 4-6 right thigh/shin/foot, 7-9 left thigh/shin/foot,
# 10-11 right upper/lower arm, 12-13 left upper/lower arm.
_ABDOMEN = ("abdomen_x", "abdomen_y", "abdomen_z")
_RIGHT_HIP = ("right_hip_x", "right_hip_y", "right_hip_z")
_LEFT_HIP = ("left_hip_x", "left_hip_y", "left_hip_z")
_RIGHT_ARM = ("right_shoulder1", "right_shoulder2", "right_elbow")
_LEFT_ARM = ("left_shoulder1", "left_shoulder2", "left_elbow")
HUMANOID = Scenario(
    edges=(
        _ABDOMEN,
        _RIGHT_HIP,
        _LEFT_HIP,
        _LEFT_ARM,
        _RIGHT_ARM,
        ("left_knee", *_LEFT_HIP),
        ("right_knee", *_RIGHT_HIP),
        ("left_shoulder1", "left_shoulder2", *_ABDOMEN),
        ("right_shoulder1", "right_shoulder2", *_ABDOMEN),
        (*_ABDOMEN, *_LEFT_HIP),
        (*_ABDOMEN, *_RIGHT_HIP),
    ),
    partitions={
        "9|8": (
            (*_ABDOMEN, *_RIGHT_ARM, *_LEFT_ARM),
            (*_RIGHT_HIP, "right_knee", *_LEFT_HIP, "left_knee"),
        ),
        "17x1": tuple(
            (joint,)
            for joint in "abdomen_y abdomen_z abdomen_x right_hip_x right_hip_z right_hip_y right_knee left_hip_x "
            "left_hip_z left_hip_y left_knee right_shoulder1 right_shoulder2 right_elbow left_shoulder1 left_shoulder2 "
            "left_elbow".split()
        ),
    },
    depth0_categories=("qpos", "qvel", "cinert", "cvel", "qfrc_actuator", "cfrc_ext"),
    bodies={
        "abdomen_y": (1, 2, 3),
        "abdomen_z": (1, 2, 3),
        "abdomen_x": (3, 4, 7),
        **dict.fromkeys(_RIGHT_HIP, (4, 5)),
        "right_knee": (5, 6),
        **dict.fromkeys(_LEFT_HIP, (7, 8)),
        "left_knee": (8, 9),
        "right_shoulder1": (1, 10, 11),
        "right_shoulder2": (1, 10, 11),
        "right_elbow": (11,),
        "left_shoulder1": (1, 12, 13),
        "left_shoulder2": (1, 12, 13),
        "left_elbow": (13,),
    },
    **_FREE_ROOT,
)

SCENARIOS = {"HalfCheetah": HALF_CHEETAH, "Hopper": HOPPER, "Walker2d": WALKER2D, "Ant": ANT, "Humanoid": HUMANOID}

JOINT_CATEGORIES = ("qpos", "qvel", "qfrc_actuator")
"""Local categories read per joint (qfrc_actuator at the joint's dof)."""
BODY_CATEGORIES = {"cinert": 10, "cvel": 6, "cfrc_ext": 6}
"""Local categories read per body, with their width; each body is reported once per agent and category."""
GLOBAL_CATEGORIES = ("qpos", "qvel")
