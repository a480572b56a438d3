import casadi as ca
import numpy as np

from hybridstab.hybrid.compiled import NativeFunction, VMFunction, cache_dir, compile_functions


def functions():
    x = ca.SX.sym("x", 3)
    M = ca.SX.sym("M", 2, 3)
    F = ca.vertcat(ca.sin(x[0]) * x[1], x[2] ** 3, ca.exp(-x[0]))
    return [
        ca.Function("t_vec", [x], [F, ca.jacobian(F, x)]),
        ca.Function("t_mat", [x, M], [ca.mtimes(M, x), M.T * 2]),
    ]


def test_native_matches_casadi_and_is_cached(monkeypatch, tmp_path):
    monkeypatch.setenv("HYBRIDSTAB_CACHE_DIR", str(tmp_path))
    fns = compile_functions(functions(), "unit")
    assert all(isinstance(f, NativeFunction) for f in fns.values())
    libs = list(tmp_path.glob("unit-*.so"))
    assert len(libs) == 1 and cache_dir() == tmp_path
    rng = np.random.default_rng(0)
    x = rng.normal(size=3)
    M = rng.normal(size=(2, 3))
    ref = functions()
    F, J = fns["t_vec"](x)
    F_ref, J_ref = (np.array(v) for v in ref[0](x))
    np.testing.assert_allclose(F, F_ref.ravel(), rtol=1e-15)
    np.testing.assert_allclose(J, J_ref, rtol=1e-15)
    Mx, Mt = fns["t_mat"](x, M)
    np.testing.assert_allclose(Mx, M @ x, rtol=1e-14)
    np.testing.assert_allclose(Mt, 2 * M.T, rtol=1e-15)
    # A second build reuses the cached library instead of compiling again.
    stamp = libs[0].stat().st_mtime_ns
    compile_functions(functions(), "unit")
    assert list(tmp_path.glob("unit-*.so")) == libs and libs[0].stat().st_mtime_ns == stamp


def test_fallback_to_virtual_machine(monkeypatch, tmp_path):
    monkeypatch.setenv("HYBRIDSTAB_CACHE_DIR", str(tmp_path))
    monkeypatch.setenv("HYBRIDSTAB_NO_COMPILE", "1")
    fns = compile_functions(functions(), "vm")
    assert all(isinstance(f, VMFunction) for f in fns.values())
    assert not list(tmp_path.glob("*.so"))
    x = np.array([0.1, 0.2, 0.3])
    F, J = fns["t_vec"](x)
    assert F.shape == (3,) and J.shape == (3, 3)


def test_a_failed_evaluation_is_a_floating_point_error_in_either_kind(monkeypatch, tmp_path):
    """A QR solve of a singular matrix: the virtual machine's RuntimeError becomes the same
    FloatingPointError a compiled function's error return gives (the simulator reports
    either as an integration failure)."""
    import pytest

    monkeypatch.setenv("HYBRIDSTAB_CACHE_DIR", str(tmp_path))
    monkeypatch.setenv("HYBRIDSTAB_NO_COMPILE", "1")
    A = ca.MX.sym("A", 2, 2)
    solve = ca.Function("t_solve", [A], [ca.densify(ca.solve(A, ca.MX.ones(2), "qr"))])
    f = compile_functions([], "vm_solve", composites=[lambda fns: solve])["t_solve"]
    np.testing.assert_allclose(f(np.eye(2))[0], [1.0, 1.0])
    with pytest.raises(FloatingPointError, match="t_solve: evaluation failed"):
        f(np.zeros((2, 2)))


def test_native_inputs_are_checked(monkeypatch, tmp_path):
    import pytest

    monkeypatch.setenv("HYBRIDSTAB_CACHE_DIR", str(tmp_path))
    f = compile_functions(functions(), "checks")["t_mat"]
    with pytest.raises(ValueError, match="t_mat: expected 2 inputs, got 1"):
        f(np.zeros(3))
    with pytest.raises(ValueError, match="t_mat: input 1 must have 6 elements, got 4"):
        f(np.zeros(3), np.zeros((2, 2)))


def test_large_sets_compile_side_by_side_with_composites_beside_their_callees(
    monkeypatch, tmp_path
):
    """Above SPLIT_INSTRUCTIONS the functions go to SPLIT_LIBRARIES libraries; a composite
    (an MX function calling two of them through QR solves) shares a library with what it
    calls, and every function evaluates as CasADi does."""
    import hybridstab.hybrid.compiled as compiled

    monkeypatch.setenv("HYBRIDSTAB_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(compiled, "SPLIT_INSTRUCTIONS", 1)

    def composite(fns):
        x = ca.MX.sym("x", 3)
        F, J = fns["t_vec"](x)
        return ca.Function("t_both", [x], [ca.densify(ca.solve(J + 3 * ca.MX.eye(3), F, "qr"))])

    fns = compile_functions(functions(), "split", composites=[composite])
    libs = sorted(tmp_path.glob("split.*.so"))
    assert len(libs) == 2
    assert fns["t_both"].library == fns["t_vec"].library != fns["t_mat"].library
    x = np.array([0.3, -0.2, 0.5])
    F, J = (np.array(v) for v in functions()[0](x))
    np.testing.assert_allclose(fns["t_both"](x)[0], np.linalg.solve(J + 3 * np.eye(3), F.ravel()))
    np.testing.assert_allclose(fns["t_mat"](x, np.ones((2, 3)))[0], np.ones((2, 3)) @ x)
