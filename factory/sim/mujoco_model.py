"""Compile a Scene into the MuJoCo execution model: the real, unsmoothed, second-order world.

The object is a free body on a table with friction and gravity, whatever its planning model;
the arms are the same kinematic trees as in the planner with position actuators (kp = K_a,
critically damped; torque-limited only with SimParams.actuator_force_limits) and gravity
compensation; friction cones are elliptic (pyramidal ones let a
squeezed cylinder creep sideways).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from factory.contact.scene import (
    Cylinder,
    Scene,
    link_frames,
    matrix_to_quat_wxyz,
    relative,
    rpy_to_matrix,
    sphere_name,
    sphere_names,
)


def _set_pose(element, T: np.ndarray) -> None:
    element.pos = T[:3, 3]
    element.quat = matrix_to_quat_wxyz(T[:3, :3])


def _robot_geom(body, bit: int, others: int, scene: Scene, name: str, kind, size, pos, friction: float, rgba) -> None:
    """A collision geom of robot `bit`: it touches the object and other robots (`others`), never
    its own robot."""
    g = body.add_geom()
    g.name, g.type, g.size, g.pos = name, kind, size, pos
    g.friction = [friction, 0.005, 0.0001]
    g.condim = 3
    g.solref = list(scene.sim.solref)
    g.contype = bit
    g.conaffinity = others & ~bit
    g.mass = 0.0
    g.rgba = rgba


VISUAL_RGBA = {"link": [0.55, 0.57, 0.62, 1.0], "base": [0.3, 0.3, 0.34, 1.0], "marker": [1.0, 0.85, 0.1, 1.0]}
GHOST_RGBA = [0.15, 0.85, 0.35, 0.3]


def _visual(g, rgba) -> None:
    """A geom that is only seen: it collides with nothing (contype 0) and weighs nothing."""
    g.contype = g.conaffinity = 0
    g.group = 2
    g.mass = 0.0
    g.rgba = rgba


def _object_markers(body, shape, rgba_x, rgba_z) -> None:
    """Plates that show the object's orientation: a cylinder looks the same at every yaw, a cube
    after every quarter turn. Visual only (no contacts; the body's inertia is explicit)."""
    if isinstance(shape, Cylinder):
        m = body.add_geom()
        m.type = mujoco.mjtGeom.mjGEOM_BOX
        m.size = [shape.radius * 0.45, shape.radius * 0.12, 0.002]
        m.pos = [shape.radius * 0.5, 0.0, shape.height / 2 + 0.002]  # a bar on the top face, along +x
        _visual(m, rgba_x)
        return
    half = [s / 2 for s in shape.size]
    for axis, rgba in ((0, rgba_x), (2, rgba_z)):
        m = body.add_geom()
        m.type = mujoco.mjtGeom.mjGEOM_BOX
        size = [0.3 * h for h in half]
        size[axis] = 0.001
        pos = [0.0, 0.0, 0.0]
        pos[axis] = half[axis] + 0.001
        m.size, m.pos = size, pos
        _visual(m, rgba)


# Render-only plates on the cube's other four faces (+x and +z carry the simulated model's), so
# that a video of a pitch shows which face comes up: -x blue-green, +y green, -y magenta, -z white.
FACE_RGBA = {
    (0, -1): [0.1, 0.7, 0.8, 1.0],
    (1, 1): [0.2, 0.8, 0.2, 1.0],
    (1, -1): [0.85, 0.2, 0.8, 1.0],
    (2, -1): [0.95, 0.95, 0.95, 1.0],
}


def _other_face_markers(body, shape) -> None:
    half = [s / 2 for s in shape.size]
    for (axis, sign), rgba in FACE_RGBA.items():
        m = body.add_geom()
        m.type = mujoco.mjtGeom.mjGEOM_BOX
        size = [0.3 * h for h in half]
        size[axis] = 0.001
        pos = [0.0, 0.0, 0.0]
        pos[axis] = sign * (half[axis] + 0.001)
        m.size, m.pos = size, pos
        _visual(m, rgba)


def _add_render_geoms(spec: mujoco.MjSpec, scene: Scene) -> None:
    """What a video needs beyond the simulation: each arm's links as capsules between its joints
    and a base under its root, orientation markers on the object, and the goal pose as a
    translucent ghost (a mocap body, moved per demo). The simulated model never has them."""
    for robot in scene.robots:
        T_model = link_frames(robot)
        radii = [sph.radius for link in robot.links for sph in link.spheres]
        radius = 0.6 * float(np.median(radii)) if radii else 0.02  # thinner than the collision spheres
        root = spec.body(f"{robot.name}/{robot.links[0].name}")
        base = root.add_geom()
        base.type = mujoco.mjtGeom.mjGEOM_CYLINDER
        base.size = [radius * 2.2, radius * 0.6, 0.0]
        _visual(base, VISUAL_RGBA["base"])
        for joint in robot.ordered_joints():
            child = spec.body(f"{robot.name}/{joint.child}")
            p = relative(T_model[joint.child], T_model[joint.parent])[
                :3, 3
            ]  # the parent's origin, in the child's frame
            if np.linalg.norm(p) < 1e-4:
                continue
            g = child.add_geom()
            g.type = mujoco.mjtGeom.mjGEOM_CAPSULE
            g.fromto = [0.0, 0.0, 0.0, *p]
            g.size = [radius, 0.0, 0.0]
            _visual(g, VISUAL_RGBA["link"])
    obj = scene.obj
    if isinstance(obj.shape, Cylinder):
        _object_markers(spec.body(obj.name), obj.shape, VISUAL_RGBA["marker"], VISUAL_RGBA["marker"])
    else:
        _other_face_markers(spec.body(obj.name), obj.shape)
    ghost = spec.worldbody.add_body()
    ghost.name = "goal_ghost"
    ghost.mocap = True
    g = ghost.add_geom()
    grow = 1.03  # a little larger than the object, so the two never share a surface (no flicker)
    if isinstance(obj.shape, Cylinder):
        g.type = mujoco.mjtGeom.mjGEOM_CYLINDER
        g.size = [grow * obj.shape.radius, grow * obj.shape.height / 2, 0.0]
    else:
        g.type = mujoco.mjtGeom.mjGEOM_BOX
        g.size = [grow * s / 2 for s in obj.shape.size]
    _visual(g, GHOST_RGBA)
    _object_markers(ghost, obj.shape, [1.0, 0.85, 0.1, 0.4], [0.9, 0.15, 0.1, 0.4])
    _add_render_lights(spec)


# Render-only lighting (docs/rendering.md). Without lights of its own a model is lit by MuJoCo's
# headlight alone (ambient 0.1, diffuse 0.4) in front of a black background: the hand's dark
# palm and links came out nearly black. Directional lights have no position, so the same set
# suits a 25 cm hand and a 2 m table; lights are visual only (no physics reads them), and the
# simulated model has none.
HEADLIGHT = {"ambient": 0.25, "diffuse": 0.35, "specular": 0.1}
LIGHTS = (  # (direction it shines in, diffuse, specular, casts a shadow)
    ((0.3, 0.2, -1.0), 0.4, 0.2, True),  # key: from above
    ((-0.6, -0.7, -0.4), 0.2, 0.0, False),  # fill: from the other side, low
)
SKY_RGB = ([0.82, 0.86, 0.92], [0.42, 0.45, 0.5])  # the background's gradient, top to bottom


def _add_render_lights(spec: mujoco.MjSpec) -> None:
    hl = spec.visual.headlight
    hl.ambient, hl.diffuse, hl.specular = ([v] * 3 for v in HEADLIGHT.values())
    for direction, diffuse, specular, shadow in LIGHTS:
        light = spec.worldbody.add_light()
        light.type = mujoco.mjtLightType.mjLIGHT_DIRECTIONAL
        light.dir = np.asarray(direction) / np.linalg.norm(direction)
        light.diffuse, light.specular, light.ambient = [diffuse] * 3, [specular] * 3, [0.0] * 3
        light.castshadow = shadow
    sky = spec.add_texture()
    sky.name, sky.type, sky.builtin = "sky", mujoco.mjtTexture.mjTEXTURE_SKYBOX, mujoco.mjtBuiltin.mjBUILTIN_GRADIENT
    sky.rgb1, sky.rgb2 = SKY_RGB
    sky.width = sky.height = 256


def build_mujoco_spec(scene: Scene, render: bool = False) -> mujoco.MjSpec:
    """An MjSpec of the scene (compile it with `.compile()`); `render` adds the geoms only a
    video needs (`_add_render_geoms`)."""
    spec = mujoco.MjSpec()
    spec.modelname = scene.name
    spec.compiler.degree = False  # MjSpec defaults to degrees; every angle here is in radians
    spec.option.timestep = scene.sim.timestep
    spec.option.impratio = scene.sim.impratio
    spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.option.gravity = np.asarray(scene.contact.gravity, float)

    n_rob = len(scene.robots)
    robot_bits = (1 << n_rob) - 1
    obj_bit, table_bit = 1 << n_rob, 1 << (n_rob + 1)
    world = spec.worldbody

    if scene.table is not None:
        t = scene.table
        g = world.add_geom()
        g.name = "table"
        # A plane, not a box: MuJoCo's cylinder-plane contact is analytic and rests flat, while
        # cylinder-box goes through the general convex collider and rocks the cylinder.
        g.type = mujoco.mjtGeom.mjGEOM_PLANE
        g.size = [t.size[0] / 2, t.size[1] / 2, 0.05]
        g.pos = [0.5, 0.0, t.top_height]
        g.friction = [t.friction, 0.005, 0.0001]
        g.priority = 1  # the table's friction wins over the object's on their contact
        g.solref = list(scene.sim.solref)
        g.contype, g.conaffinity = table_bit, obj_bit
        g.rgba = [0.6, 0.5, 0.4, 1.0]

    obj = scene.obj
    body = world.add_body()
    body.name = obj.name
    body.pos = [0.6, 0.0, obj.plane_height]
    body.add_freejoint().name = f"{obj.name}_free"  # its translational damping: build_mujoco_world
    body.explicitinertial = True
    body.ipos = [0.0, 0.0, 0.0]  # must be set: left unset it is not the body origin
    body.iquat = [1.0, 0.0, 0.0, 0.0]
    body.mass = obj.mass
    body.inertia = list(obj.inertia_diag)
    g = body.add_geom()
    g.name = f"{obj.name}_geom"
    if isinstance(obj.shape, Cylinder):
        g.type = mujoco.mjtGeom.mjGEOM_CYLINDER
        g.size = [obj.shape.radius, obj.shape.height / 2, 0.0]
    else:
        g.type = mujoco.mjtGeom.mjGEOM_BOX
        g.size = [s / 2 for s in obj.shape.size]
    g.friction = [obj.friction, 0.005, 0.0001]
    g.condim = 3
    g.solref = list(scene.sim.solref)
    g.contype, g.conaffinity = obj_bit, robot_bits | table_bit
    g.rgba = [0.2, 0.5, 0.9, 1.0]
    if not isinstance(obj.shape, Cylinder):
        # The cube's plates (yellow +x, red +z) are in the simulated model too, as they were
        # before render-only geoms existed; visual only, they change nothing in the simulation.
        _object_markers(body, obj.shape, [1.0, 0.85, 0.1, 1.0], [0.9, 0.15, 0.1, 1.0])

    for ri, robot in enumerate(scene.robots):
        bit = 1 << ri
        T_model = link_frames(robot)
        bodies = {}
        root = robot.links[0]
        rb = world.add_body()
        rb.name = f"{robot.name}/{root.name}"
        _set_pose(rb, robot.base.matrix() @ T_model[root.name])
        bodies[root.name] = rb
        for joint in robot.ordered_joints():
            child = bodies[joint.parent].add_body()
            child.name = f"{robot.name}/{joint.child}"
            _set_pose(child, relative(T_model[joint.parent], T_model[joint.child]))
            bodies[joint.child] = child
            if joint.kind == "revolute":
                jn = child.add_joint()
                jn.name = f"{robot.name}/{joint.name}"
                jn.type = mujoco.mjtJoint.mjJNT_HINGE
                axis = T_model[joint.child][:3, :3].T @ np.asarray(joint.axis, float)
                jn.axis = axis / np.linalg.norm(axis)
                jn.range = [joint.lower, joint.upper]
                jn.limited = mujoco.mjtLimited.mjLIMITED_TRUE
                jn.armature = 0.01
                act = spec.add_actuator()
                act.name = jn.name
                act.target = jn.name
                act.trntype = mujoco.mjtTrn.mjTRN_JOINT
                act.set_to_position(kp=joint.kp, dampratio=1.0)
                act.ctrlrange = [joint.lower, joint.upper]
                act.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
                limit = scene.sim.force_limit(joint.effort)
                if limit is not None:  # off: MjSpec's defaults (forcelimited auto, range 0 0: none)
                    act.forcerange = [-limit, limit]
                    act.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
        for link in robot.links:
            b = bodies[link.name]
            b.gravcomp = 1.0
            b.explicitinertial = True
            b.mass = link.inertial.mass
            b.ipos = list(link.inertial.com)
            b.iquat = (
                matrix_to_quat_wxyz(rpy_to_matrix(link.inertial.axes_rpy))
                if any(link.inertial.axes_rpy)
                else [1.0, 0.0, 0.0, 0.0]
            )
            b.inertia = list(link.inertial.diag)

            colour = [0.95, 0.45, 0.1, 1.0] if ri == 0 else [0.3, 0.8, 0.3, 1.0]
            others = robot_bits | obj_bit
            for k, sph in enumerate(link.spheres):
                _robot_geom(
                    b,
                    bit,
                    others,
                    scene,
                    sphere_name(robot, link, k),
                    mujoco.mjtGeom.mjGEOM_SPHERE,
                    [sph.radius, 0.0, 0.0],
                    list(sph.center),
                    sph.friction,
                    colour,
                )
            for k, box in enumerate(link.boxes):
                _robot_geom(
                    b,
                    bit,
                    others,
                    scene,
                    f"{robot.name}/{link.name}/box{k}",
                    mujoco.mjtGeom.mjGEOM_BOX,
                    [s / 2 for s in box.size],
                    list(box.center),
                    box.friction,
                    [0.35, 0.35, 0.4, 1.0],
                )
    if render:
        _add_render_geoms(spec, scene)
    return spec


@dataclass
class MujocoWorld:
    """A compiled MuJoCo scene with maps between its state and the planner's configuration."""

    scene: Scene
    model: mujoco.MjModel
    data: mujoco.MjData
    obj_qpos: int  # address of the object's free joint in qpos
    obj_dof: int
    robot_qpos: np.ndarray  # qpos addresses of the actuated joints, planner order
    robot_dof: np.ndarray
    actuators: np.ndarray  # actuator ids, planner order
    sphere_geoms: np.ndarray  # geom ids in the planner's sphere order

    def set_plan_state(self, q: np.ndarray) -> None:
        """Put the world at planner configuration q, at rest, with commands holding the arms.

        Nothing of what ran before is kept but the goal ghost: all of mjData is reset, the
        constraint solver's warm start (qacc_warmstart) included, so that a chunk executes the
        same whether the world is fresh or has run other chunks and demos before (a worker
        reuses one world for every demo it makes).
        """
        q = np.asarray(q, float)
        d = self.data
        mocap_pos, mocap_quat = d.mocap_pos.copy(), d.mocap_quat.copy()
        mujoco.mj_resetData(self.model, d)
        d.mocap_pos[:], d.mocap_quat[:] = mocap_pos, mocap_quat
        d.qpos[self.obj_qpos : self.obj_qpos + 7] = self.object_qpos(q)
        rq = q[self.n_obj_q :]
        d.qpos[self.robot_qpos] = rq
        d.ctrl[self.actuators] = rq
        mujoco.mj_forward(self.model, d)

    @property
    def n_obj_q(self) -> int:
        return 3 if self.scene.obj.motion == "planar" else 7

    def object_qpos(self, q: np.ndarray) -> np.ndarray:
        """Free-joint qpos (xyz, quat wxyz) of the object at planner configuration q."""
        if self.scene.obj.motion == "planar":
            x, y, yaw = q[:3]
            return np.array([x, y, self.scene.obj.plane_height, np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])
        qx, qy, qz, qw = q[3:7]  # Pinocchio stores xyzw
        return np.array([q[0], q[1], q[2], qw, qx, qy, qz])

    def plan_state(self) -> np.ndarray:
        """The planner configuration of the current state (planar: the object's x, y, yaw)."""
        d = self.data
        pos = d.qpos[self.obj_qpos : self.obj_qpos + 3]
        w, x, y, z = d.qpos[self.obj_qpos + 3 : self.obj_qpos + 7]
        if self.scene.obj.motion == "planar":
            yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
            obj = np.array([pos[0], pos[1], yaw])
        else:
            obj = np.array([pos[0], pos[1], pos[2], x, y, z, w])
        return np.concatenate([obj, d.qpos[self.robot_qpos]])

    def track(self, u_from: np.ndarray, u_to: np.ndarray, duration: float) -> None:
        """Ramp the position commands linearly from u_from to u_to over `duration` seconds."""
        n = max(1, int(round(duration / self.model.opt.timestep)))
        for k in range(1, n + 1):
            self.data.ctrl[self.actuators] = u_from + (u_to - u_from) * (k / n)
            mujoco.mj_step(self.model, self.data)

    def sphere_positions(self) -> np.ndarray:
        """World positions (S, 3) of the robot spheres, in the planner's order."""
        return self.data.geom_xpos[self.sphere_geoms].copy()

    def set_goal(self, pose: np.ndarray) -> None:
        """Move the goal ghost (a world built with `render`) to an object pose."""
        body = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, "goal_ghost")
        if body < 0:
            return
        qpos = self.object_qpos(np.concatenate([np.asarray(pose, float), np.zeros(len(self.robot_qpos))]))
        m = self.model.body_mocapid[body]
        self.data.mocap_pos[m], self.data.mocap_quat[m] = qpos[:3], qpos[3:]

    def max_penetration(self) -> float:
        """Deepest current contact penetration (m, >= 0)."""
        d = self.data
        return float(max([0.0] + [-d.contact[i].dist for i in range(d.ncon)]))


def build_mujoco_world(scene: Scene, render: bool = False) -> MujocoWorld:
    """Compile `scene` and index its joints, actuators and sphere geoms in planner order
    (`render`: with the render-only geoms, for videos)."""
    model = build_mujoco_spec(scene, render).compile()
    data = mujoco.MjData(model)
    names = scene.joint_names()
    jids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n) for n in names]
    aids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, n) for n in names]
    gids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, n) for n in sphere_names(scene)]
    oj = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, f"{scene.obj.name}_free")
    # A joint's damping is one number for all its dofs; the object's goes on translation only
    # (see ObjectSpec.damping), so it is set per dof on the compiled model.
    model.dof_damping[model.jnt_dofadr[oj] : model.jnt_dofadr[oj] + 3] = scene.obj.damping
    model.dof_damping[model.jnt_dofadr[oj] + 3 : model.jnt_dofadr[oj] + 6] = scene.obj.rotational_damping
    return MujocoWorld(
        scene=scene,
        model=model,
        data=data,
        obj_qpos=int(model.jnt_qposadr[oj]),
        obj_dof=int(model.jnt_dofadr[oj]),
        robot_qpos=np.array([model.jnt_qposadr[j] for j in jids], dtype=int),
        robot_dof=np.array([model.jnt_dofadr[j] for j in jids], dtype=int),
        actuators=np.array(aids, dtype=int),
        sphere_geoms=np.array(gids, dtype=int),
    )


def object_tilt(world: MujocoWorld) -> float:
    """Angle (rad) between the object's axis and the world vertical: 0 while it stands upright."""
    w, x, y, z = world.data.qpos[world.obj_qpos + 3 : world.obj_qpos + 7]
    zz = 1.0 - 2.0 * (x * x + y * y)  # world z-component of the body z-axis
    return float(np.arccos(np.clip(zz, -1.0, 1.0)))
