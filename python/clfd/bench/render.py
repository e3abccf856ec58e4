"""Five-view observations per second: ours against MuJoCo and PyBullet, same machine, same run.

    python -m clfd.bench.render [--res 128 224] [--seconds 3]

One observation = one control step (20 Hz, 12 physics steps at 240 Hz) + the five cameras
(wrist, front, top, overhead, right; the poses of clfd's default scene) rendered and read back.
Ours: the scripted demonstrator in the bundled low-poly Panda scene, rendering pipelined
with physics. MuJoCo (if installed): pybullet_data's Panda URDF with a table, a box and a goal
pad, rendered through EGL with shadows and multisampling off, its fastest setting. PyBullet
(if installed): the same scene with its TinyRenderer. The peers step with a fixed joint
velocity sweep; physics is included in every figure.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import tempfile
import time

import numpy as np

from clfd import _native

TABLE = ([0.35, 0.0, -0.025], [0.7, 0.6, 0.025])
BOX = ([0.5, 0.1, 0.025], 0.025)
GOAL = ([0.4, -0.2, 0.002], [0.06, 0.06, 0.002])


def _xyaxes(eye, target, up):
    forward = np.asarray(target, float) - eye
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, up)
    right /= np.linalg.norm(right)
    return right, np.cross(right, forward)


def pybullet_rate(cameras, res: int, seconds: float) -> float:
    import pybullet as p
    import pybullet_data

    client = p.connect(p.DIRECT)
    p.setAdditionalSearchPath(pybullet_data.getDataPath())
    p.setGravity(0, 0, -9.81)
    p.setTimeStep(1 / 240)

    def box(half, pos, rgba, mass=0.0):
        col = p.createCollisionShape(p.GEOM_BOX, halfExtents=half)
        vis = p.createVisualShape(p.GEOM_BOX, halfExtents=half, rgbaColor=rgba)
        return p.createMultiBody(mass, col, vis, basePosition=pos)

    box(TABLE[1], TABLE[0], [0.55, 0.42, 0.3, 1])
    robot = p.loadURDF("franka_panda/panda.urdf", useFixedBase=True)
    box([BOX[1]] * 3, BOX[0], [0.85, 0.08, 0.08, 1], mass=0.1)
    box(GOAL[1], GOAL[0], [0.1, 0.7, 0.2, 1])
    hand = 11
    projections = {
        c["name"]: p.computeProjectionMatrixFOV(c["fov_y"], 1.0, c["near"], c["far"])
        for c in cameras
    }
    start, steps = time.perf_counter(), 0
    while time.perf_counter() - start < seconds:
        t = steps * 0.05
        for j in range(7):
            p.setJointMotorControl2(
                robot, j, p.VELOCITY_CONTROL, targetVelocity=0.5 * np.sin(t + j)
            )
        for _ in range(12):
            p.stepSimulation()
        pos, orn = p.getLinkState(robot, hand)[4:6]
        rot = np.array(p.getMatrixFromQuaternion(orn)).reshape(3, 3)
        for c in cameras:
            eye, target, up = (np.array(c[k]) for k in ("eye", "target", "up"))
            if c["mount"] == "hand":
                eye, target, up = rot @ eye + pos, rot @ target + pos, rot @ up
            view = p.computeViewMatrix(eye.tolist(), target.tolist(), up.tolist())
            p.getCameraImage(res, res, view, projections[c["name"]], renderer=p.ER_TINY_RENDERER)
        steps += 1
    p.disconnect(client)
    return steps / (time.perf_counter() - start)


def mujoco_rate(cameras, res: int, seconds: float) -> float:
    os.environ.setdefault("MUJOCO_GL", "egl")
    import mujoco
    import pybullet_data

    urdf = pathlib.Path(pybullet_data.getDataPath()) / "franka_panda" / "panda.urdf"
    text = urdf.read_text()
    # MuJoCo reads URDF but strips mesh directories unless told otherwise.
    extension = f'<mujoco><compiler meshdir="{urdf.parent}" strippath="false"/></mujoco>'
    text = text.replace("package://", "").replace(
        '<robot name="panda">', f'<robot name="panda">{extension}', 1
    )
    with tempfile.NamedTemporaryFile("w", suffix=".urdf", dir=urdf.parent, delete=False) as f:
        f.write(text)
    try:
        spec = mujoco.MjSpec.from_file(f.name)
    finally:
        os.unlink(f.name)
    world = spec.worldbody
    world.add_geom(
        type=mujoco.mjtGeom.mjGEOM_BOX, pos=TABLE[0], size=TABLE[1], rgba=[0.55, 0.42, 0.3, 1]
    )
    cube = world.add_body(pos=BOX[0])
    cube.add_freejoint()
    cube.add_geom(
        type=mujoco.mjtGeom.mjGEOM_BOX, size=[BOX[1]] * 3, mass=0.1, rgba=[0.85, 0.08, 0.08, 1]
    )
    world.add_geom(
        type=mujoco.mjtGeom.mjGEOM_BOX,
        pos=GOAL[0],
        size=GOAL[1],
        rgba=[0.1, 0.7, 0.2, 1],
        contype=0,
        conaffinity=0,
    )
    hand = next(b for b in spec.bodies if b.name == "panda_hand")
    for c in cameras:
        eye = np.array(c["eye"], float)
        x, y = _xyaxes(eye, c["target"], c["up"])
        parent = hand if c["mount"] == "hand" else world
        parent.add_camera(name=c["name"], pos=eye, xyaxes=[*x, *y], fovy=c["fov_y"])
    model = spec.compile()
    model.opt.timestep = 1 / 240
    model.vis.quality.shadowsize = 0
    model.vis.quality.offsamples = 0
    data = mujoco.MjData(model)
    renderer = mujoco.Renderer(model, res, res)
    start, steps = time.perf_counter(), 0
    while time.perf_counter() - start < seconds:
        data.qvel[:7] = 0.5 * np.sin(steps * 0.05 + np.arange(7))
        for _ in range(12):
            mujoco.mj_step(model, data)
        for c in cameras:
            renderer.update_scene(data, camera=c["name"])
            renderer.render()
        steps += 1
    renderer.close()
    return steps / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--res", type=int, nargs="+", default=[128, 224])
    parser.add_argument("--seconds", type=float, default=3.0)
    args = parser.parse_args()
    for res in args.res:
        ours = _native.render_throughput(res, args.seconds)
        cameras = ours["cameras"]
        line = (
            f"{res}x{res}: clfd {ours['observations_per_s']:.0f} obs/s "
            f"({ours['triangles_per_view']} triangles/view, {ours['adapter']}; physics alone "
            f"{ours['physics_steps_per_s']:.0f} steps/s)"
        )
        for name, rate in [("MuJoCo", mujoco_rate), ("PyBullet", pybullet_rate)]:
            try:
                theirs = rate(cameras, res, args.seconds)
            except ImportError:
                line += f"; {name} not installed"
                continue
            line += (
                f"; {name} {theirs:.1f} obs/s (clfd is {ours['observations_per_s'] / theirs:.1f}x)"
            )
        print(line)


if __name__ == "__main__":
    main()
