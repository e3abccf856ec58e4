"""Five-view observations per second: ours against MuJoCo and PyBullet, same machine, same run.

    python -m clfd.bench.render [--res 128 224] [--seconds 3] [--demos 8]
                                [--part machine single] [--robot bundled real]

One observation = one control step (20 Hz, 12 physics steps at 240 Hz) + the five cameras
(wrist, front, top, overhead, right; the poses of clfd's default scene) rendered and read back.

``--part machine`` (first, the figure that counts): the whole machine for both, store writes
included. Ours: ``generate_demos`` with one job per core writing a data set (MCAP, zstd) to a
temporary folder, for each robot (``bundled``: the low-poly Panda in the Rust crate; ``real``:
example-robot-data's Panda, the Python default, drawn at the low level of detail from its
simplified collision meshes). MuJoCo (if installed): one process per core, each stepping and
rendering the same scene and appending every observation's raw RGB to a file; their rates are
summed. MuJoCo is measured twice, between and after ours, and the mean is compared. CPU ms
per observation (all threads of every process, from getrusage / process_time) is printed
beside each rate: on a machine shared with other work it is the steadier comparison.

``--part single``: one process each, render and physics only (no store): ours rendering
pipelined with physics, MuJoCo and PyBullet (if installed).

MuJoCo draws pybullet_data's Panda (3440 triangles) when pybullet is installed, else
example-robot-data's collision meshes (the robot ``real`` loads); in both, a table, a box and
a goal pad, rendered through EGL with shadows and multisampling off, its fastest setting, and
stepped with a fixed joint velocity sweep. PyBullet uses its TinyRenderer. Physics is included
in every figure. MuJoCo is not a dependency of clfd: ``pip install mujoco`` to compare.
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import pathlib
import re
import resource
import tempfile
import time

import numpy as np

from clfd import _native
from clfd.data import panda_urdf

# MuJoCo picks its GL back end when first imported: headless EGL, before any import of it.
os.environ.setdefault("MUJOCO_GL", "egl")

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


def _mujoco_panda_spec():
    """pybullet_data's Panda when pybullet is installed, else example-robot-data's (its STL
    collision meshes: MuJoCo cannot read the DAE visuals). Returns (spec, description)."""
    import mujoco

    try:
        import pybullet_data
    except ImportError:
        pybullet_data = None
    if pybullet_data is not None:
        urdf = pathlib.Path(pybullet_data.getDataPath()) / "franka_panda" / "panda.urdf"
        text = urdf.read_text().replace("package://", "")
        meshdir, what = f' meshdir="{urdf.parent}"', "pybullet_data's Panda"
    else:
        found = panda_urdf()
        if found is None:
            raise ImportError("neither pybullet_data nor example-robot-data is installed")
        urdf = pathlib.Path(found)
        # package://example-robot-data/robots/... lives under share/, four folders up.
        text = urdf.read_text().replace("package://", f"{urdf.parents[4]}/")
        text = re.sub(r"<visual>.*?</visual>", "", text, flags=re.S)
        meshdir, what = "", "example-robot-data's Panda (collision meshes)"
    # MuJoCo reads URDF but strips mesh directories unless told otherwise.
    extension = f'<mujoco><compiler{meshdir} strippath="false"/></mujoco>'
    text = text.replace('<robot name="panda">', f'<robot name="panda">{extension}', 1)
    return mujoco.MjSpec.from_string(text), what


def mujoco_rate(cameras, res: int, seconds: float) -> float:
    """MuJoCo five-view observations/s in this process, render and physics only."""
    steps, elapsed, _ = mujoco_run(cameras, res, seconds)
    return steps / elapsed


def mujoco_run(
    cameras, res: int, seconds: float, write_to: str | None = None
) -> tuple[int, float, float]:
    """Runs MuJoCo for about ``seconds``: (observations, wall seconds, CPU seconds of this
    process, its GL threads included). With ``write_to``, every observation's raw RGB images
    are appended to that file (the store write)."""
    import mujoco

    spec, _ = _mujoco_panda_spec()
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
    out = open(write_to, "wb") if write_to else None  # noqa: SIM115 (closed below)
    start, cpu, steps = time.perf_counter(), time.process_time(), 0
    while time.perf_counter() - start < seconds:
        data.qvel[:7] = 0.5 * np.sin(steps * 0.05 + np.arange(7))
        for _ in range(12):
            mujoco.mj_step(model, data)
        for c in cameras:
            renderer.update_scene(data, camera=c["name"])
            image = renderer.render()
            if out is not None:
                out.write(image.tobytes())
        steps += 1
    elapsed, cpu = time.perf_counter() - start, time.process_time() - cpu
    if out is not None:
        out.close()
    renderer.close()
    return steps, elapsed, cpu


def _mujoco_worker(args: tuple) -> tuple[int, float, float]:
    cameras, res, seconds, write_to = args
    return mujoco_run(cameras, res, seconds, write_to)


def mujoco_machine_rate(
    cameras, res: int, seconds: float, processes: int, folder: str
) -> tuple[float, float]:
    """MuJoCo on the whole machine: ``processes`` processes, each writing its observations,
    started together. Returns (the sum of their observations/s, CPU ms per observation)."""
    jobs = [
        (cameras, res, seconds, os.path.join(folder, f"mujoco-{i}.rgb")) for i in range(processes)
    ]
    with multiprocessing.get_context("spawn").Pool(processes) as pool:
        runs = pool.map(_mujoco_worker, jobs)
    steps = sum(r[0] for r in runs)
    return sum(r[0] / r[1] for r in runs), 1e3 * sum(r[2] for r in runs) / steps


def _cpu_seconds() -> float:
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def clfd_machine_rate(
    robot: str | None, res: int, demos: int, jobs: int, folder: str
) -> tuple[float, float]:
    """Our generator on the whole machine: ``jobs`` workers writing a data set of ``demos``
    five-view demos. Returns (observations (control steps) per second, start-up included,
    CPU ms per observation)."""
    out = tempfile.mkdtemp(dir=folder)
    start, cpu = time.perf_counter(), _cpu_seconds()
    report = _native.generate_demos(
        out, demos=demos, resolution=res, jobs=jobs, robot_urdf=robot, progress=False
    )
    elapsed, cpu = time.perf_counter() - start, _cpu_seconds() - cpu
    steps = report["frames"] / 5
    return steps / elapsed, 1e3 * cpu / steps


def single(res_list: list[int], seconds: float) -> None:
    print("one process each, render and physics only (no store):")
    for res in res_list:
        ours = _native.render_throughput(res, seconds)
        cameras = ours["cameras"]
        line = (
            f"{res}x{res}: clfd {ours['observations_per_s']:.0f} obs/s "
            f"({ours['triangles_per_view']} triangles/view, {ours['adapter']}; physics alone "
            f"{ours['physics_steps_per_s']:.0f} steps/s)"
        )
        for name, rate in [("MuJoCo", mujoco_rate), ("PyBullet", pybullet_rate)]:
            try:
                theirs = rate(cameras, res, seconds)
            except ImportError:
                line += f"; {name} not installed"
                continue
            line += (
                f"; {name} {theirs:.1f} obs/s (clfd is {ours['observations_per_s'] / theirs:.1f}x)"
            )
        print(line)


def machine(res_list: list[int], seconds: float, demos: int, robots: list[str]) -> None:
    cores = len(os.sched_getaffinity(0))
    urdfs = {"bundled": None, "real": panda_urdf()}
    if urdfs["real"] is None and "real" in robots:
        print("example-robot-data is not installed: measuring the bundled Panda only")
        robots = [r for r in robots if r != "real"]
    cameras = _native.render_throughput(64, 0.05)["cameras"]
    try:
        import mujoco  # noqa: F401

        _, mujoco_robot = _mujoco_panda_spec()
    except ImportError:
        mujoco_robot = None
    print(
        f"whole machine ({cores} cores, load average {os.getloadavg()[0]:.2f}), store writes "
        f"included: clfd generate_demos with {cores} jobs, {demos} demos; MuJoCo "
        + (f"{cores} processes, {mujoco_robot}" if mujoco_robot else "not installed")
    )
    with tempfile.TemporaryDirectory() as folder:
        for res in res_list:
            ours, theirs = {}, []
            for robot in robots:
                ours[robot] = clfd_machine_rate(urdfs[robot], res, demos, cores, folder)
                if mujoco_robot:
                    theirs.append(mujoco_machine_rate(cameras, res, seconds, cores, folder))
            for robot, (rate, cpu) in ours.items():
                line = f"{res}x{res} {robot:>8} Panda: clfd {rate:.0f} obs/s ({cpu:.2f} CPU ms/obs)"
                if theirs:
                    mj = float(np.mean([t[0] for t in theirs]))
                    mj_cpu = float(np.mean([t[1] for t in theirs]))
                    runs = ", ".join(f"{t[0]:.0f}" for t in theirs)
                    line += (
                        f", MuJoCo {mj:.0f} obs/s ({mj_cpu:.2f} CPU ms/obs; runs: {runs}), "
                        f"clfd/MuJoCo {rate / mj:.2f}x by rate, {mj_cpu / cpu:.2f}x by CPU time"
                    )
                print(line)
    print(f"load average at the end: {os.getloadavg()[0]:.2f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--res", type=int, nargs="+", default=[128, 224])
    parser.add_argument("--seconds", type=float, default=3.0)
    parser.add_argument("--demos", type=int, default=8, help="demos per clfd whole-machine run")
    parser.add_argument("--part", nargs="+", choices=["machine", "single"], default=None)
    parser.add_argument("--robot", nargs="+", choices=["bundled", "real"], default=None)
    args = parser.parse_args()
    parts = args.part or ["machine", "single"]
    if "machine" in parts:
        machine(args.res, args.seconds, args.demos, args.robot or ["bundled", "real"])
    if "single" in parts:
        single(args.res, args.seconds)


if __name__ == "__main__":
    main()
