"""clfd.metrics against a plain numpy reference, on random data and on hand-made cases."""

import os
import subprocess
import sys

import clfd
import numpy as np
import pytest
from clfd import metrics


def reference_distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    a, b = a.astype(np.float64), b.astype(np.float64)
    return np.sqrt(((a[:, None, :] - b[None, :, :]) ** 2).sum(-1))


def reference_alignment_error(a: np.ndarray, b: np.ndarray) -> float:
    j = reference_distances(a, b).argmin(axis=1)
    return 100.0 * np.abs(np.arange(len(a)) - j).mean() / len(a)


def assert_same_neighbours(a, b, index, distance):
    d = reference_distances(a, b)
    best = d.min(axis=1)
    # Where f32 rounding picks another candidate, it must be as near as the best within rounding.
    chosen = d[np.arange(len(a)), index]
    np.testing.assert_allclose(chosen, best, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(distance, chosen, rtol=1e-5, atol=1e-5)
    assert np.mean(index == d.argmin(axis=1)) > 0.99


@pytest.mark.parametrize("la,lb,dim", [(1, 1, 1), (37, 53, 32), (300, 211, 32), (64, 64, 7)])
def test_nearest_neighbours_match_numpy(la, lb, dim):
    rng = np.random.default_rng(la + lb + dim)
    a = rng.standard_normal((la, dim), dtype=np.float32)
    b = rng.standard_normal((lb, dim), dtype=np.float32)
    index, distance = metrics.nearest_neighbours(a, b)
    assert index.dtype == np.int64 and distance.dtype == np.float32
    assert_same_neighbours(a, b, index, distance)


def test_alignment_error_matches_numpy_on_random_views():
    rng = np.random.default_rng(1)
    for length in (5, 80, 257):
        a = rng.standard_normal((length, 32), dtype=np.float32)
        b = a + 0.5 * rng.standard_normal((length, 32), dtype=np.float32)
        assert metrics.alignment_error(a, b) == pytest.approx(reference_alignment_error(a, b))


def test_identical_views_have_zero_error():
    a = np.random.default_rng(2).standard_normal((100, 32), dtype=np.float32)
    assert metrics.alignment_error(a, a) == 0.0


@pytest.mark.parametrize("length", [10, 11, 100])
def test_reversed_view_gives_the_known_value(length):
    t = np.arange(length, dtype=np.float32)
    a = np.stack([t, np.sin(t), 0.1 * t], axis=1)
    want = 50.0 if length % 2 == 0 else 100.0 * (length**2 - 1) / (2 * length**2)
    assert metrics.alignment_error(a, a[::-1]) == pytest.approx(want)


def test_ties_go_to_the_lower_index():
    b = np.zeros((6, 4), dtype=np.float32)
    b[1] = b[4] = 1.0
    b[[0, 2, 3, 5]] = 5.0
    index, distance = metrics.nearest_neighbours(np.ones((1, 4), dtype=np.float32), b)
    assert index.tolist() == [1] and distance.tolist() == [0.0]


def test_set_averages_every_ordered_pair_of_every_demo():
    rng = np.random.default_rng(3)
    demos = []
    for length, views in [(30, 2), (45, 3), (12, 5)]:
        base = rng.standard_normal((length, 32), dtype=np.float32)
        demos.append(
            [base + rng.standard_normal(base.shape, dtype=np.float32) for _ in range(views)]
        )
    want = [
        reference_alignment_error(views[q], views[r])
        for views in demos
        for q in range(len(views))
        for r in range(len(views))
        if q != r
    ]
    mean, pairs = metrics.alignment_error_set(demos, return_pairs=True)
    assert pairs.shape == (2 + 6 + 20, 4)
    np.testing.assert_allclose(pairs[:, 3], want)
    assert mean == pytest.approx(np.mean(want))
    assert metrics.alignment_error_set(demos) == pytest.approx(mean)


def test_cosine_similarity_matches_numpy():
    rng = np.random.default_rng(4)
    a = rng.standard_normal((70, 32), dtype=np.float32)
    b = rng.standard_normal((41, 32), dtype=np.float32)
    b[3] = 0.0
    norms = np.linalg.norm(b, axis=1, keepdims=True)
    b_unit = np.divide(b, norms, out=np.zeros_like(b), where=norms > 0)
    want = (a / np.linalg.norm(a, axis=1, keepdims=True)) @ b_unit.T
    np.testing.assert_allclose(metrics.cosine_similarity(a, b), want, atol=1e-5)


def test_float64_and_non_contiguous_inputs_are_converted():
    rng = np.random.default_rng(5)
    a64 = rng.standard_normal((50, 64))
    strided = a64[:, ::2]
    assert not strided.flags.c_contiguous
    b = np.ascontiguousarray(strided, dtype=np.float32)
    assert metrics.alignment_error(strided, b) == 0.0


@pytest.mark.parametrize(
    "a,b,message",
    [
        (np.zeros((3,), np.float32), np.zeros((3, 2), np.float32), "a: expected a 2-d"),
        (np.zeros((3, 2), np.float32), np.zeros((3, 4), np.float32), "b has D = 4"),
        (np.zeros((0, 2), np.float32), np.zeros((3, 2), np.float32), "a: sequence is empty"),
        (np.full((3, 2), np.nan, np.float32), np.zeros((3, 2), np.float32), "a: value NaN"),
        (np.zeros((3, 2), np.float32), np.full((3, 2), np.inf, np.float32), "b: value inf"),
        (np.zeros((3, 2), np.float32), np.zeros((4, 2), np.float32), "b has 4"),
        ("abc", np.zeros((3, 2), np.float32), "a: cannot be read"),
    ],
)
def test_bad_input_raises_a_value_error_naming_the_argument(a, b, message):
    with pytest.raises(clfd.InvalidInputError, match=message) as caught:
        metrics.alignment_error(a, b)
    assert isinstance(caught.value, ValueError) and isinstance(caught.value, clfd.ClfdError)


def test_native_module_refuses_what_the_wrapper_would_convert():
    from clfd import _native

    with pytest.raises(clfd.InvalidInputError, match="dtype float32, got float64"):
        _native.cosine_similarity(np.zeros((2, 2)), np.zeros((2, 2), np.float32))
    strided = np.zeros((4, 4), np.float32)[:, ::2]
    with pytest.raises(clfd.InvalidInputError, match="not C-contiguous"):
        _native.nearest_neighbours(strided, strided)
    with pytest.raises(clfd.InvalidInputError, match="expected a numpy array, got list"):
        _native.alignment_error([[1.0]], np.zeros((1, 1), np.float32))


def test_set_rejects_bad_structure():
    one = np.zeros((3, 2), np.float32)
    with pytest.raises(clfd.InvalidInputError, match="no demos"):
        metrics.alignment_error_set([])
    with pytest.raises(clfd.InvalidInputError, match=r"demos\[1\] has 1 view"):
        metrics.alignment_error_set([[one, one], [one]])
    with pytest.raises(clfd.InvalidInputError, match=r"demos\[0\]\[1\] has 2"):
        metrics.alignment_error_set([[one, one[:2]]])


@pytest.mark.parametrize("length", [1, 47, 300, 1000])
def test_every_supported_kernel_path_gives_the_baseline_indices(length):
    rng = np.random.default_rng(length)
    a = rng.standard_normal((length, 32), dtype=np.float32)
    b = rng.standard_normal((length + 5, 32), dtype=np.float32)
    want, _ = metrics.nearest_neighbours(a, b, isa="baseline")
    assert metrics.instruction_sets()[-1] == "baseline"
    for isa in metrics.instruction_sets():
        index, distance = metrics.nearest_neighbours(a, b, isa=isa)
        np.testing.assert_array_equal(index, want, err_msg=isa)
        assert_same_neighbours(a, b, index, distance)
        sim = metrics.cosine_similarity(a, b, isa=isa)
        np.testing.assert_allclose(
            sim, metrics.cosine_similarity(a, b, isa="baseline"), atol=1e-6, err_msg=isa
        )


def run_with_isa(value: str, code: str) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ, CLFD_ISA=value)
    return subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120
    )


def test_clfd_isa_forces_every_supported_path():
    code = (
        "import numpy as np; from clfd import metrics; "
        "a = np.random.default_rng(0).standard_normal((200, 32), dtype=np.float32); "
        "print(metrics.instruction_set(), metrics.nearest_neighbours(a, a[::-1].copy())[0].sum())"
    )
    outputs = {}
    for isa in metrics.instruction_sets():
        done = run_with_isa(isa, code)
        assert done.returncode == 0, done.stderr
        name, checksum = done.stdout.split()
        assert name == isa
        outputs[isa] = checksum
    assert len(set(outputs.values())) == 1, outputs


def test_clfd_isa_refuses_unknown_or_unavailable_paths():
    code = "from clfd import metrics; metrics.alignment_error([[0.0]], [[1.0]])"
    done = run_with_isa("sse9", code)
    assert done.returncode != 0
    assert 'CLFD_ISA: unknown instruction set "sse9"' in done.stderr
    missing = [isa for isa in ("avx512", "avx2") if isa not in metrics.instruction_sets()]
    for isa in missing:
        done = run_with_isa(isa, code)
        assert f"CLFD_ISA: this CPU cannot run the {isa} kernels" in done.stderr
    with pytest.raises(clfd.InvalidInputError, match="isa: unknown instruction set"):
        metrics.nearest_neighbours(np.ones((2, 2)), np.ones((2, 2)), isa="neon")


@pytest.mark.parametrize("offset", [0.0, 100.0, 1000.0, -1000.0])
def test_a_common_offset_does_not_change_a_zero_alignment_error(offset):
    # Regression test for #16: ranking by |b|^2 - 2 a.b in f32 gave 17.95 points at offset 1000.
    rng = np.random.default_rng(16)
    t = np.arange(300)[:, None]
    x = np.sin(0.005 * t * (1 + np.arange(32)) + np.arange(32))
    a = (x + offset).astype(np.float32)
    b = (x + 0.003 * rng.uniform(-1, 1, x.shape) + offset).astype(np.float32)
    assert reference_alignment_error(a, b) == 0.0
    for isa in metrics.instruction_sets():
        index, _ = metrics.nearest_neighbours(a, b, isa=isa)
        np.testing.assert_array_equal(index, np.arange(300), err_msg=isa)
    assert metrics.alignment_error(a, b) == 0.0
    assert metrics.alignment_error_set([[a, b, a]]) == 0.0


def test_complex_huge_and_oversized_inputs_were_accepted_misreported_or_aborted():
    a = np.ones((4, 3), dtype=np.float32)
    with pytest.raises(clfd.InvalidInputError, match="complex values"):
        metrics.nearest_neighbours(a.astype(np.complex64), a)
    with pytest.raises(clfd.InvalidInputError, match="do not fit float32"):
        metrics.alignment_error(np.full((4, 3), 1e300), a)  # was "NaN or inf"
    # 200k x 32 against itself: a 160 GB result that aborted the process.
    big = np.zeros((200_000, 32), dtype=np.float32)
    with pytest.raises(clfd.InvalidInputError, match="more than the .* available"):
        metrics.cosine_similarity(big, big)
