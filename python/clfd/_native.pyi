"""Type stubs for the Rust extension ``clfd._native``. Import from ``clfd`` instead.

Every function here takes C-contiguous float32 arrays as they are, without copying, and
releases the GIL while it works. Anything else is refused with ``InvalidInputError``: the
wrappers in ``clfd.metrics`` convert first.
"""

from typing import Final, Self, TypedDict, final, type_check_only

import numpy as np
import numpy.typing as npt

__all__ = [
    "__version__",
    "ClfdError",
    "DataError",
    "DemoStore",
    "GENERATOR_VERSION",
    "generate_defaults",
    "generate_demos",
    "resolve_robot_urdf",
    "robot_info",
    "verify_demos",
    "InvalidInputError",
    "ImageDemoWriter",
    "Sim",
    "create_image_dataset",
    "render_throughput",
    "alignment_error",
    "alignment_error_set",
    "cosine_similarity",
    "k_nearest_neighbours",
    "kendall_tau",
    "kendall_tau_pairs",
    "metrics_instruction_set",
    "metrics_instruction_sets",
    "nearest_neighbours",
    "PHASES",
]

__version__: Final[str]
PHASES: Final[tuple[str, ...]]
"""The scripted demonstrator's phases in order (``approach`` ... ``retreat``): the values of
``states()["phase"]`` index it."""
GENERATOR_VERSION: Final[int]
"""The revision of demo generation this build writes into a simulated data set's manifest
(``generator_version``; 0 in data sets made before the goal-pad fix of #27)."""

class ClfdError(Exception):
    """Root of every error raised by clfd."""

@final
class InvalidInputError(ClfdError, ValueError):
    """An argument has the wrong shape, type or value; the message names it."""

@final
class DataError(ClfdError, OSError, ValueError):
    """A file is missing, truncated or corrupt; the message names it."""

_F32Matrix = npt.NDArray[np.float32]

# The dict-shaped results, for type checkers only (plain dicts at run time).

@type_check_only
class DemoInfo(TypedDict):
    """One completed demo, as ``DemoStore.demos()`` lists it."""

    index: int
    split: str
    seed: int
    steps: int
    success: bool
    stage_boundary: int | None
    has_robot_state: bool

@type_check_only
class DemoStates(TypedDict):
    """A demo's per-step arrays (``L`` steps), as ``DemoStore.states()`` returns them."""

    joint_positions: npt.NDArray[np.float32]
    joint_velocities: npt.NDArray[np.float32]
    finger_positions: npt.NDArray[np.float32]
    tcp_position: npt.NDArray[np.float32]
    box_position: npt.NDArray[np.float32]
    box_rotation: npt.NDArray[np.float32]
    goal_position: npt.NDArray[np.float32]
    action: npt.NDArray[np.float32]
    gripper_command: npt.NDArray[np.float32]
    stage: npt.NDArray[np.uint8]
    success: npt.NDArray[np.bool_]
    grasped: npt.NDArray[np.bool_]
    picked: npt.NDArray[np.bool_]
    phase: npt.NDArray[np.int8]

@type_check_only
class GenerateReport(TypedDict):
    """What a ``generate_demos`` run did."""

    written: int
    skipped: int
    failed_seeds: list[int]
    given_up: list[int]
    frames: int
    seconds: float

@type_check_only
class GenerateDefaults(TypedDict):
    """The generation options ``generate_demos`` uses for those left ``None``."""

    demos: int
    resolution: int
    seed: int
    jobs: int
    shard: tuple[int, int]
    splits: tuple[int, int, int]
    png: bool
    progress: bool

@type_check_only
class RobotInfo(TypedDict):
    """A robot as a data set's manifest records it."""

    name: str
    urdf: str | None
    urdf_sha256: str

@type_check_only
class SimState(TypedDict):
    """The world after a step or reset; poses ``[x, y, z]``, quaternions ``[x, y, z, w]``."""

    step: int
    time: float
    joint_positions: npt.NDArray[np.float32]
    joint_velocities: npt.NDArray[np.float32]
    finger_positions: npt.NDArray[np.float32]
    gripper_command: float
    grasped: bool
    picked: bool
    tcp_position: npt.NDArray[np.float32]
    tcp_rotation: npt.NDArray[np.float32]
    box_position: npt.NDArray[np.float32]
    box_rotation: npt.NDArray[np.float32]
    goal_position: npt.NDArray[np.float32]
    stage: int
    success: bool

@type_check_only
class CameraInfo(TypedDict):
    """A default camera, as ``render_throughput`` describes it."""

    name: str
    mount: str
    eye: list[float]
    target: list[float]
    up: list[float]
    fov_y: float
    near: float
    far: float

@type_check_only
class RenderThroughput(TypedDict):
    """What ``render_throughput`` measured."""

    physics_steps_per_s: float
    observations_per_s: float
    adapter: str
    triangles_per_view: int
    cameras: list[CameraInfo]

def nearest_neighbours(
    query: _F32Matrix, reference: _F32Matrix, *, isa: str | None = None
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.float32]]:
    """Nearest row of ``reference`` (Euclidean) for every row of ``query``.

    ``isa`` forces a kernel path (``"avx512"``, ``"avx2"``, ``"baseline"``); ``None`` uses
    ``CLFD_ISA`` or else the best this CPU has.

    Returns:
        ``(index, distance)``, both of length ``len(query)``; ties go to the lower index.

    Raises:
        InvalidInputError: not a 2-d C-contiguous float32 array, empty, NaN/inf, the two
            embedding dimensions differ, or ``isa`` / ``CLFD_ISA`` names a path this CPU lacks.
    """

def k_nearest_neighbours(
    query: _F32Matrix, reference: _F32Matrix, k: int, *, isa: str | None = None
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.float32]]:
    """The ``k`` nearest rows of ``reference`` for every row of ``query``, nearest first, as
    ``nearest_neighbours`` ranks them.

    Returns:
        ``(index, distance)``, both ``len(query) x min(k, len(reference))``.

    Raises:
        InvalidInputError: ``k < 1``, or as ``nearest_neighbours``.
    """

def kendall_tau(query: _F32Matrix, reference: _F32Matrix) -> float:
    """Kendall's tau-b of the frame order of ``query`` against the order of its nearest
    neighbours in ``reference`` (TCC's definition); NaN where undefined.

    Raises:
        InvalidInputError: as ``nearest_neighbours``.
    """

def kendall_tau_pairs(
    sequences: list[_F32Matrix], pairs: list[tuple[int, int]]
) -> npt.NDArray[np.float64]:
    """``kendall_tau(sequences[q], sequences[r])`` for every ``(q, r)`` of ``pairs``.

    Raises:
        InvalidInputError: a negative or out-of-range index, differing embedding dimensions, or
            any array as in ``nearest_neighbours``.
    """

def alignment_error(a: _F32Matrix, b: _F32Matrix) -> float:
    """Alignment error AE(a, b) in percent (TCN definition), ``a`` and ``b`` of equal length.

    Raises:
        InvalidInputError: as ``nearest_neighbours``, or the lengths differ.
    """

def alignment_error_set(demos: list[list[_F32Matrix]]) -> tuple[float, npt.NDArray[np.float64]]:
    """Mean alignment error (percent) over every ordered pair of distinct views of every demo.

    Returns:
        ``(mean, pairs)`` where ``pairs`` is ``P x 4``: demo, query view, reference view, percent.

    Raises:
        InvalidInputError: no demos, a demo with fewer than 2 views, views of one demo of
            different lengths, or any array as in ``nearest_neighbours``.
    """

def cosine_similarity(a: _F32Matrix, b: _F32Matrix, *, isa: str | None = None) -> _F32Matrix:
    """``len(a) x len(b)`` cosine similarities; all-zero rows have similarity 0.

    ``isa`` as in ``nearest_neighbours``.

    Raises:
        InvalidInputError: as ``nearest_neighbours``.
    """

def metrics_instruction_set() -> str:
    """``"avx512"``, ``"avx2"`` or ``"baseline"``: what the metric kernels run with here.

    Raises:
        InvalidInputError: ``CLFD_ISA`` names an unknown path or one this CPU lacks.
    """

def metrics_instruction_sets() -> list[str]:
    """Every kernel path this CPU can run, best first (``"baseline"`` always last)."""

@final
class DemoStore:
    """A demo data set opened for reading (see ``clfd.data``). Pickles as its path.

    Raises:
        FileNotFoundError: no manifest at ``path``.
        DataError: a corrupt manifest or demo file (the message names it).
    """

    def __new__(cls, path: str) -> Self: ...
    @property
    def path(self) -> str: ...
    @property
    def cameras(self) -> list[str]: ...
    @property
    def width(self) -> int: ...
    @property
    def height(self) -> int: ...
    def manifest_json(self) -> str: ...
    def __len__(self) -> int: ...
    def demos(self) -> list[DemoInfo]:
        """index, split, seed, steps, success, stage_boundary, has_robot_state per demo."""
    def read_frame(self, demo: int, step: int, camera: str) -> npt.NDArray[np.uint8]:
        """H x W x 3 image; ``demo`` is a position in ``demos()``.

        Raises:
            InvalidInputError: no such demo, step or camera.
        """
    def read_batch(
        self, demos: list[int], steps: list[int], cameras: list[str]
    ) -> npt.NDArray[np.uint8]:
        """B x H x W x 3 images, read in parallel with the GIL released."""
    def states(self, demo: int) -> DemoStates:
        """Per-step arrays: joint_positions (L x 7), joint_velocities, finger_positions,
        tcp_position, box_position, box_rotation, goal_position, action (L x 8),
        gripper_command, stage (0 pick / 1 place), success, grasped, picked (the box held 2 cm
        clear of the table: the pick stage's success), phase (int8: the demonstrator's phase, a
        position in ``PHASES``; -1 in files written before phases were recorded).

        Raises:
            InvalidInputError: the demo has images only.
        """

def generate_demos(
    out: str,
    *,
    demos: int | None = None,
    resolution: int | None = None,
    cameras: list[str] | None = None,
    seed: int | None = None,
    jobs: int | None = None,
    shard: tuple[int, int] | None = None,
    png: bool | None = None,
    splits: tuple[int, int, int] | None = None,
    config: str | None = None,
    robot_urdf: str | None = None,
    search: list[str] = ...,
    progress: bool | None = None,
    random_cameras: int | None = None,
) -> GenerateReport:
    """Generates (or resumes) a data set; returns the run's report. ``robot_urdf`` (``auto``,
    ``bundled`` or a path) is resolved as :func:`resolve_robot_urdf` resolves it with
    ``search``; the robot, the scene and the log time origin go into the manifest. An option
    left ``None`` takes the Rust default (:func:`generate_defaults`)."""

def generate_defaults() -> GenerateDefaults:
    """The defaults of the generation options (Rust's ``GenerateOptions::default()``): demos,
    resolution, seed, jobs (0 = one per core), shard, splits, png, progress."""

def resolve_robot_urdf(
    robot_urdf: str | None = None, *, config: str | None = None, search: list[str] = ...
) -> str | None:
    """The robot URDF a data set is made with (``None``: the bundled low-poly Panda), resolved
    as ``clfd-gen-demos`` resolves it: ``bundled``, a path, or ``auto`` (also ``None``): the
    config's ``[robot] urdf``, ``CLFD_PANDA_URDF``, example-robot-data's Panda in one of
    ``search`` (site-packages folders), else the bundled Panda.

    Raises:
        DataError: the config cannot be read.
    """

def robot_info(urdf: str | None = None) -> RobotInfo:
    """``{"name", "urdf", "urdf_sha256"}`` of a URDF (``urdf`` absolute; ``None`` for the
    bundled Panda), as a data set's manifest records its robot.

    Raises:
        DataError: the URDF cannot be read or parsed.
    """

def verify_demos(path: str) -> list[tuple[str, str]]:
    """Every problem in a data set as (file, problem)."""

@final
class Sim:
    """One Panda world and its renderer (made on the first ``render``); see ``clfd.env``.

    Raises:
        InvalidInputError: a bad scene config value.
        DataError / FileNotFoundError: an unreadable config or URDF.
    """

    def __new__(
        cls,
        *,
        config: str | None = None,
        robot_urdf: str | None = None,
        seed: int = 0,
        scene_json: str | None = None,
    ) -> Self: ...
    def reset(self, seed: int) -> SimState:
        """Randomized box and goal of ``seed``; returns the state (as ``step``)."""
    def step(self, action: npt.NDArray[np.float32]) -> SimState:
        """8 values (7 joint velocities in rad/s, gripper in [-1, 1]) for one control period.

        Returns step, time, joint_positions, joint_velocities, finger_positions,
        gripper_command, grasped, picked, tcp_position, tcp_rotation, box_position, box_rotation,
        goal_position, stage (0 pick / 1 place), success.

        Raises:
            InvalidInputError: not 8 float32 values, or NaN/inf (the world is unchanged).
        """
    def end_effector_action(self, command: npt.NDArray[np.float32]) -> npt.NDArray[np.float32]:
        """The 8-value joint action (for ``step``) of an end-effector command of 5 float32
        values: the grasp point's displacement in metres (x, y, z, world frame) for one control
        period, a turn of the downward-pointing hand about the vertical in radians, and the
        gripper in [-1, 1]; turned into joint velocities (within the URDF limits, scaled
        together) by the world's inverse kinematics from the measured arm, as position
        control: the motors' joint targets become the solution, so a zero command holds it.

        Raises:
            InvalidInputError: not 5 float32 values, or NaN/inf.
        """
    def state(self) -> SimState: ...
    def snapshot(self) -> bytes:
        """The exact world state, for ``restore``."""
    def restore(self, snapshot: bytes) -> SimState: ...
    def render(self, cameras: list[str], resolution: int) -> npt.NDArray[np.uint8]:
        """``C x H x W x 3`` images.

        Raises:
            InvalidInputError: an unknown camera (the message lists them) or resolution.
            ClfdError: no graphics adapter.
        """
    def camera_calibrations(self, resolution: int) -> dict[str, dict[str, list[float]]]:
        """Every camera's calibration now, as a data set records it: ``{name: {"K": 9 values,
        row-major, "translation": [x, y, z], "rotation": [x, y, z, w]}}``, the optical frame
        (x right, y down, z forward) in the world and the pinhole intrinsics of a
        ``resolution`` x ``resolution`` image.

        Raises:
            InvalidInputError: a bad resolution.
            ClfdError: no graphics adapter.
        """
    def scripted_demo(self, seed: int) -> dict[str, object]:
        """The scripted demonstrator from the reset of ``seed`` to its end, without cameras:
        ``states`` (the arrays ``DemoStore.states`` gives), ``seed``, ``success``, ``steps``,
        ``stage_boundary`` (None if the box was never lifted), ``failure`` (None on success),
        ``boundary_snapshot`` (bytes or None) and ``last_snapshot`` (bytes), for ``restore``.
        The world is left at the last step."""
    def joint_limits(
        self,
    ) -> list[npt.NDArray[np.float32]]:
        """[lower, upper, velocity] limits of the 7 arm joints, from the URDF."""
    def cameras(self) -> list[str]: ...
    def control_hz(self) -> float: ...

def create_image_dataset(
    out: str,
    *,
    cameras: list[str],
    width: int,
    height: int,
    demos: int,
    splits: tuple[int, int, int],
    fps: float,
    source: str,
    png: bool = False,
) -> None:
    """Writes (or checks) the manifest of an image-only data set (see ``clfd.video``).

    Raises:
        InvalidInputError: splits that do not add up, a bad fps or size.
        DataError: a manifest with other settings exists.
    """

@final
class ImageDemoWriter:
    """One image-only demo of the data set at ``out``, written step by step; invisible to
    readers until ``finish``."""

    def __new__(cls, out: str, index: int) -> Self: ...
    def write_step(self, images: npt.NDArray[np.uint8]) -> None:
        """``C x H x W x 3`` images in the manifest's camera order.

        Raises:
            InvalidInputError: another shape, or not C-contiguous.
        """
    def steps(self) -> int: ...
    def finish(self, split: str) -> str:
        """Writes the metadata, syncs, renames into place; returns the file's path."""

def render_throughput(resolution: int = 128, seconds: float = 3.0) -> RenderThroughput:
    """Measures the simulator: physics-only control steps/s and five-view observations/s at
    ``resolution`` (pipelined), with the adapter and triangle count used and the default
    cameras.

    Raises:
        ClfdError: no graphics adapter.
    """
