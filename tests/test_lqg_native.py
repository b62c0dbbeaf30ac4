"""The in-place native products of dgps.lqg._native are bitwise the Warp-language expressions
they replace (random float64 inputs, several sizes), and they write only their outputs."""
import os

import pytest
import torch
import warp as wp

from dgps.lqg import _native


def _mats(*shapes, seed=0):
    g = torch.Generator().manual_seed(seed)
    return [torch.randn(*s, generator=g, dtype=torch.float64) for s in shapes]


def _launch(kernel, arrays, n):
    wp.init()
    wp.launch(kernel, dim=n, inputs=[wp.from_torch(a, dtype=d) for a, d in arrays], device="cpu")


@pytest.mark.parametrize("rows,cols", [(16, 16), (5, 7)])
def test_axpy_is_the_warp_expression(rows, cols):
    mat = wp.types.matrix(shape=(rows, cols), dtype=wp.float64)
    axpy = _native.axpy(mat)
    mod = wp.get_module(f"test_native_axpy_{rows}_{cols}")
    wp.set_module_options({"enable_backward": False}, module=mod)

    @wp.kernel(module=mod)
    def k(Q: wp.array(dtype=mat), S: wp.array(dtype=mat), w: wp.array(dtype=wp.float64),
          ref: wp.array(dtype=mat), got: wp.array(dtype=mat)):
        i = wp.tid()
        ref[i] = Q[i] + w[i] * S[i]
        q = Q[i]
        axpy(q, w[i], S[i])
        got[i] = q

    n = 8
    Q, S, w = _mats((n, rows, cols), (n, rows, cols), (n,))
    ref, got = torch.zeros_like(Q), torch.zeros_like(Q)
    Q0, S0 = Q.clone(), S.clone()
    _launch(k, [(Q, mat), (S, mat), (w, None), (ref, mat), (got, mat)], n)
    assert torch.equal(got, ref)
    assert torch.equal(Q, Q0) and torch.equal(S, S0)  # the array elements passed by reference
    assert not torch.equal(got, Q0)


@pytest.mark.parametrize("a,n", [(13, 16), (5, 7)])
def test_add_ftvf_is_the_warp_expression(a, n):
    mat_nn = wp.types.matrix(shape=(n, n), dtype=wp.float64)
    mat_aa = wp.types.matrix(shape=(a, a), dtype=wp.float64)
    mat_an = wp.types.matrix(shape=(a, n), dtype=wp.float64)
    add_ftvf = _native.add_ftvf(mat_nn, mat_aa, mat_an)
    mod = wp.get_module(f"test_native_ftvf_{a}_{n}")
    wp.set_module_options({"enable_backward": False}, module=mod)

    @wp.kernel(module=mod)
    def k(Q: wp.array(dtype=mat_nn), V: wp.array(dtype=mat_aa), F: wp.array(dtype=mat_an),
          ref: wp.array(dtype=mat_nn), got: wp.array(dtype=mat_nn)):
        i = wp.tid()
        Ft = F[i]
        ref[i] = Q[i] + wp.mul(wp.transpose(Ft), wp.mul(V[i], Ft))
        q = Q[i]
        v = V[i]
        add_ftvf(q, v, F[i])
        got[i] = q

    m = 8
    Q, V, F = _mats((m, n, n), (m, a, a), (m, a, n), seed=1)
    ref, got = torch.zeros_like(Q), torch.zeros_like(Q)
    _launch(k, [(Q, mat_nn), (V, mat_aa), (F, mat_an), (ref, mat_nn), (got, mat_nn)], m)
    assert torch.equal(got, ref)
    # and it is the product (against torch, to rounding)
    torch.testing.assert_close(got, Q + F.mT @ V @ F, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("dX,dU", [(12, 3), (4, 2), (3, 1)])
def test_propagate_is_the_warp_expression(dX, dU):
    f64 = wp.float64
    vec_x, vec_u = (wp.types.vector(length=d, dtype=f64) for d in (dX, dU))
    mat_xx, mat_xz, mat_ux, mat_uu, mat_xu = (wp.types.matrix(shape=s, dtype=f64) for s in (
        (dX, dX), (dX, dX + dU), (dU, dX), (dU, dU), (dX, dU)))
    propagate = _native.propagate(vec_x, vec_u, mat_xx, mat_xz, mat_ux, mat_uu)
    mod = wp.get_module(f"test_native_propagate_{dX}_{dU}")
    wp.set_module_options({"enable_backward": False}, module=mod)

    @wp.kernel(module=mod)
    def k(F: wp.array(dtype=mat_xz), f: wp.array(dtype=vec_x), W: wp.array(dtype=mat_xx),
          K: wp.array(dtype=mat_ux), kv: wp.array(dtype=vec_u), C: wp.array(dtype=mat_uu),
          mu: wp.array(dtype=vec_x), S: wp.array(dtype=mat_xx), ref_mu: wp.array(dtype=vec_x),
          ref_S: wp.array(dtype=mat_xx), got_mu: wp.array(dtype=vec_x),
          got_S: wp.array(dtype=mat_xx)):
        i = wp.tid()
        Fxz = F[i]
        A = mat_xx()
        Fu = mat_xu()
        for r in range(dX):
            for c in range(dX):
                A[r, c] = Fxz[r, c]
            for c in range(dU):
                Fu[r, c] = Fxz[r, dX + c]
        A = A + wp.mul(Fu, K[i])
        ref_mu[i] = wp.mul(A, mu[i]) + wp.mul(Fu, kv[i]) + f[i]
        ref_S[i] = (wp.mul(wp.mul(A, S[i]), wp.transpose(A))
                    + wp.mul(wp.mul(Fu, C[i]), wp.transpose(Fu)) + W[i])
        mn = vec_x()
        Sn = mat_xx()
        propagate(mn, Sn, F[i], f[i], W[i], K[i], kv[i], C[i], mu[i], S[i])
        got_mu[i] = mn
        got_S[i] = Sn

    m = 8
    F, f, W, K, kv, C, mu, S = _mats((m, dX, dX + dU), (m, dX), (m, dX, dX), (m, dU, dX), (m, dU),
                                     (m, dU, dU), (m, dX), (m, dX, dX), seed=2)
    out = [torch.zeros(m, dX, dtype=torch.float64), torch.zeros(m, dX, dX, dtype=torch.float64)]
    out += [torch.zeros_like(o) for o in out]
    types = [mat_xz, vec_x, mat_xx, mat_ux, vec_u, mat_uu, vec_x, mat_xx, vec_x, mat_xx, vec_x,
             mat_xx]
    _launch(k, list(zip([F, f, W, K, kv, C, mu, S, *out], types)), m)
    ref_mu, ref_S, got_mu, got_S = out
    assert torch.equal(got_mu, ref_mu) and torch.equal(got_S, ref_S)
    A = F[..., :dX] + F[..., dX:] @ K
    Fu = F[..., dX:]
    torch.testing.assert_close(got_S, A @ S @ A.mT + Fu @ C @ Fu.mT + W, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(got_mu, (A @ mu[..., None])[..., 0] + (Fu @ kv[..., None])[..., 0]
                               + f, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("dX,dU", [(12, 3), (4, 2), (3, 1)])
def test_step_cost_is_the_warp_expression(dX, dU):
    f64 = wp.float64
    dZ = dX + dU
    vec_x, vec_u, vec_z = (wp.types.vector(length=d, dtype=f64) for d in (dX, dU, dZ))
    mat_xx, mat_ux, mat_uu, mat_zz = (wp.types.matrix(shape=s, dtype=f64) for s in (
        (dX, dX), (dU, dX), (dU, dU), (dZ, dZ)))
    step_cost = _native.step_cost(vec_x, vec_u, vec_z, mat_xx, mat_ux, mat_uu, mat_zz)
    mod = wp.get_module(f"test_native_step_cost_{dX}_{dU}")
    wp.set_module_options({"enable_backward": False}, module=mod)

    @wp.kernel(module=mod)
    def k(L: wp.array(dtype=mat_zz), l: wp.array(dtype=vec_z), c: wp.array(dtype=f64),
          mu: wp.array(dtype=vec_x), S: wp.array(dtype=mat_xx), K: wp.array(dtype=mat_ux),
          kv: wp.array(dtype=vec_u), C: wp.array(dtype=mat_uu), ref: wp.array(dtype=f64),
          got: wp.array(dtype=f64)):
        i = wp.tid()
        Li = L[i]
        Si = S[i]
        Ki = K[i]
        mu_u = wp.mul(Ki, mu[i]) + kv[i]
        KS = wp.mul(Ki, Si)
        Suu = wp.mul(KS, wp.transpose(Ki)) + C[i]
        z = vec_z()
        for r in range(dX):
            z[r] = mu[i][r]
        for r in range(dU):
            z[dX + r] = mu_u[r]
        tr = f64(0.0)
        for r in range(dX):
            for s in range(dX):
                tr += Li[r, s] * Si[r, s]
        for r in range(dU):
            for s in range(dX):
                tr += f64(2.0) * Li[dX + r, s] * KS[r, s]
            for s in range(dU):
                tr += Li[dX + r, dX + s] * Suu[r, s]
        ref[i] = f64(0.5) * wp.dot(z, wp.mul(Li, z)) + wp.dot(l[i], z) + c[i] + f64(0.5) * tr
        got[i] = step_cost(L[i], l[i], c[i], mu[i], S[i], K[i], kv[i], C[i])

    m = 16
    L, l, c, mu, S, K, kv, C = _mats((m, dZ, dZ), (m, dZ), (m,), (m, dX), (m, dX, dX),
                                     (m, dU, dX), (m, dU), (m, dU, dU), seed=3)
    L, S = (L + L.mT) / 2, S @ S.mT  # the formula's trace assumes symmetric L and S
    ref, got = torch.zeros(m, dtype=torch.float64), torch.zeros(m, dtype=torch.float64)
    types = [mat_zz, vec_z, None, vec_x, mat_xx, mat_ux, vec_u, mat_uu, None, None]
    _launch(k, list(zip([L, l, c, mu, S, K, kv, C, ref, got], types)), m)
    assert torch.equal(got, ref)
    # and it is the formula (against torch, to rounding)
    z = torch.cat([mu, (K @ mu[..., None])[..., 0] + kv], -1)
    KS = K @ S
    Sz = torch.cat([torch.cat([S, KS.mT], -1), torch.cat([KS, KS @ K.mT + C], -1)], -2)
    want = (0.5 * (z[:, None, :] @ L @ z[..., None])[:, 0, 0] + (l * z).sum(-1) + c
            + 0.5 * (L * Sz).sum((-2, -1)))
    torch.testing.assert_close(got, want, rtol=1e-10, atol=1e-10)


def test_lqg_kernel_modules_compile_for_cuda_without_a_gpu(tmp_path):
    """The native snippets and the stacking kernel must also be valid CUDA: NVRTC (shipped
    with warp-lang) compiles the sweep and expected-cost modules to sm_90 PTX here, so the
    CUDA path is at least compiled on a machine without a GPU (the CUDA tests run it)."""
    from warp._src import context

    from dgps.lqg import _cost_kernels, _sweep_kernels

    wp.init()
    if 90 not in (context.runtime.nvrtc_supported_archs or ()):
        pytest.skip("this warp-lang build has no NVRTC for sm_90")
    mods = [_sweep_kernels.build(12, 3, 3).module, _cost_kernels.build(12, 3).module]
    for i, mod in enumerate(mods):
        out = tmp_path / str(i)
        wp.compile_aot_module(mod, arch=90, module_dir=str(out), use_ptx=True)
        ptx = [f for f in os.listdir(out) if f.endswith(".sm90.ptx")]
        assert len(ptx) == 1 and (out / ptx[0]).stat().st_size > 0
