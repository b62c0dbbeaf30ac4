"""In-place dense products of the LQG kernels as Warp native functions (C++ snippets).

Warp-language matrix expressions give every intermediate its own matrix value: `Q = Q + w * S`
loads S, writes w * S, writes the sum and copies it back, 2 KB each at 16 x 16. In the fused
sweep these copies, not the arithmetic, took most of the time (docs/performance.md, change 28).
The functions here take their matrices by reference (`wp.ref`, also straight from an array
element) and write the result in place, with the loops over a row's elements innermost so that
the compiler vectorizes them.

Each result is bitwise what the Warp-language expression named in the docstring gives: every
product element is Warp's `mul` order, an fma chain over k starting from zero; a matrix-vector
product is Warp's, columns multiplied and added in order without fma; sums are added in the
expression's order. tests/test_lqg_native.py checks this against the Warp-language forms.
float64 only; the sizes are fixed per generated function.
"""
import functools

import warp as wp

__all__ = ["axpy", "add_ftvf", "propagate", "step_cost"]


def _row_product(acc: str, K: int, J: int, a: str, b: str) -> str:
    """C++ for one output row of a product in Warp's `mul` order: acc[j] = sum_k a * b as an fma
    chain over k from zero, the loop over j innermost (vectorized). a is a C++ expression in k,
    b in k and j."""
    return (f"double {acc}[{J}] = {{0.0}};\n"
            f"for (int k = 0; k < {K}; ++k) {{\n"
            f"    const double a_ik = {a};\n"
            f"    for (int j = 0; j < {J}; ++j) {acc}[j] = fma(a_ik, {b}, {acc}[j]);\n"
            f"}}\n")


@functools.lru_cache(maxsize=None)
def axpy(mat_t):
    """axpy(Q: ref mat, w, S: ref mat): Q = Q + w * S."""
    rows, cols = mat_t._shape_

    @wp.func_native(f"""
    double* __restrict__ q = &Q.data[0][0];
    const double* __restrict__ s = &S.data[0][0];
    for (int i = 0; i < {rows * cols}; ++i) q[i] = q[i] + w * s[i];
    """)
    def axpy_(Q: wp.ref[mat_t], w: wp.float64, S: wp.ref[mat_t]): ...

    return axpy_


@functools.lru_cache(maxsize=None)
def add_ftvf(mat_nn, mat_aa, mat_an):
    """add_ftvf(Q: ref [n, n], V: ref [a, a], F: ref [a, n]): Q = Q + F' (V F)."""
    a, n = mat_an._shape_

    @wp.func_native(f"""
    const double* __restrict__ f = &F.data[0][0];
    const double* __restrict__ v = &V.data[0][0];
    double* __restrict__ q = &Q.data[0][0];
    double vf[{a} * {n}];
    for (int i = 0; i < {a}; ++i) {{
        {_row_product("acc", a, n, f"v[i * {a} + k]", f"f[k * {n} + j]")}
        for (int j = 0; j < {n}; ++j) vf[i * {n} + j] = acc[j];
    }}
    for (int i = 0; i < {n}; ++i) {{
        {_row_product("acc", a, n, f"f[k * {n} + i]", f"vf[k * {n} + j]")}
        for (int j = 0; j < {n}; ++j) q[i * {n} + j] = q[i * {n} + j] + acc[j];
    }}
    """)
    def add_ftvf_(Q: wp.ref[mat_nn], V: wp.ref[mat_aa], F: wp.ref[mat_an]): ...

    return add_ftvf_


@functools.lru_cache(maxsize=None)
def propagate(vec_x, vec_u, mat_xx, mat_xz, mat_ux, mat_uu):
    """propagate(mu_n, S_n, Fxz, f, W, K, kv, C, mu, S), all by reference, writes
    mu_n = (A mu + Fu kv) + f and S_n = (A S A' + Fu C Fu') + W, with A = Fx + Fu K
    (Fxz = [Fx, Fu]; S_n not symmetrized): `_cost_kernels.step_funcs`' forward step."""
    X, U = mat_ux._shape_[1], mat_ux._shape_[0]
    Z = X + U

    @wp.func_native(f"""
    const double* __restrict__ F = &Fxz.data[0][0];
    const double* __restrict__ Kp = &K.data[0][0];
    const double* __restrict__ Sp = &S.data[0][0];
    const double* __restrict__ Cp = &C.data[0][0];
    double A[{X * X}], At[{X * X}], AS[{X * X}], FuC[{X * U}];
    for (int i = 0; i < {X}; ++i) {{
        {_row_product("acc", U, X, f"F[i * {Z} + {X} + k]", f"Kp[k * {X} + j]")}
        for (int j = 0; j < {X}; ++j) A[i * {X} + j] = F[i * {Z} + j] + acc[j];
    }}
    for (int i = 0; i < {X}; ++i) {{
        double s = A[i * {X}] * mu.c[0], s2 = F[i * {Z} + {X}] * kv.c[0];
        for (int k = 1; k < {X}; ++k) s = s + A[i * {X} + k] * mu.c[k];
        for (int k = 1; k < {U}; ++k) s2 = s2 + F[i * {Z} + {X} + k] * kv.c[k];
        mu_n.c[i] = (s + s2) + f.c[i];
        for (int j = 0; j < {X}; ++j) At[j * {X} + i] = A[i * {X} + j];
        for (int j = 0; j < {U}; ++j) {{
            double t = 0.0;
            for (int k = 0; k < {U}; ++k) t = fma(F[i * {Z} + {X} + k], Cp[k * {U} + j], t);
            FuC[i * {U} + j] = t;
        }}
    }}
    for (int i = 0; i < {X}; ++i) {{
        {_row_product("acc", X, X, f"A[i * {X} + k]", f"Sp[k * {X} + j]")}
        for (int j = 0; j < {X}; ++j) AS[i * {X} + j] = acc[j];
    }}
    for (int i = 0; i < {X}; ++i) {{
        {_row_product("p1", X, X, f"AS[i * {X} + k]", f"At[k * {X} + j]")}
        {_row_product("p2", U, X, f"FuC[i * {U} + k]", f"F[j * {Z} + {X} + k]")}
        for (int j = 0; j < {X}; ++j) S_n.data[i][j] = (p1[j] + p2[j]) + W.data[i][j];
    }}
    """)
    def propagate_(mu_n: wp.ref[vec_x], S_n: wp.ref[mat_xx], Fxz: wp.ref[mat_xz],
                   f: wp.ref[vec_x], W: wp.ref[mat_xx], K: wp.ref[mat_ux], kv: wp.ref[vec_u],
                   C: wp.ref[mat_uu], mu: wp.ref[vec_x], S: wp.ref[mat_xx]): ...

    return propagate_


@functools.lru_cache(maxsize=None)
def step_cost(vec_x, vec_u, vec_z, mat_xx, mat_ux, mat_uu, mat_zz):
    """step_cost(L, l, c, mu, S, K, kv, C) -> float64, all but c by reference: the Laplace
    expected cost of one step, 0.5 z'Lz + l'z + c + 0.5 tr(L Sigma_z) with z = [mu; K mu + kv],
    Sigma_z = [[S, SK'], [KS, KSK' + C]]: `_cost_kernels.step_funcs`' step cost, its trace and
    dot products summed in the same sequential order."""
    X, U = mat_ux._shape_[1], mat_ux._shape_[0]
    Z = X + U

    @wp.func_native(f"""
    const double* __restrict__ Lp = &L.data[0][0];
    const double* __restrict__ Sp = &S.data[0][0];
    const double* __restrict__ Kp = &K.data[0][0];
    double z[{Z}], KS[{U * X}], Suu[{U * U}], Lz[{Z}];
    for (int i = 0; i < {X}; ++i) z[i] = mu.c[i];
    for (int i = 0; i < {U}; ++i) {{
        double s = Kp[i * {X}] * mu.c[0];
        for (int k = 1; k < {X}; ++k) s = s + Kp[i * {X} + k] * mu.c[k];
        z[{X} + i] = s + kv.c[i];
        {_row_product("acc", X, X, f"Kp[i * {X} + k]", f"Sp[k * {X} + j]")}
        for (int j = 0; j < {X}; ++j) KS[i * {X} + j] = acc[j];
    }}
    for (int i = 0; i < {U}; ++i)
        for (int j = 0; j < {U}; ++j) {{
            double t = 0.0;
            for (int k = 0; k < {X}; ++k) t = fma(KS[i * {X} + k], Kp[j * {X} + k], t);
            Suu[i * {U} + j] = t + C.data[i][j];
        }}
    double tr = 0.0;
    for (int i = 0; i < {X}; ++i)
        for (int j = 0; j < {X}; ++j) tr = tr + Lp[i * {Z} + j] * Sp[i * {X} + j];
    for (int i = 0; i < {U}; ++i) {{
        for (int j = 0; j < {X}; ++j) tr = tr + (2.0 * Lp[({X} + i) * {Z} + j]) * KS[i * {X} + j];
        for (int j = 0; j < {U}; ++j) tr = tr + Lp[({X} + i) * {Z} + {X} + j] * Suu[i * {U} + j];
    }}
    for (int i = 0; i < {Z}; ++i) Lz[i] = Lp[i * {Z}] * z[0];
    for (int k = 1; k < {Z}; ++k)
        for (int i = 0; i < {Z}; ++i) Lz[i] = Lz[i] + Lp[i * {Z} + k] * z[k];
    double zLz = 0.0, lz = 0.0;
    for (int i = 0; i < {Z}; ++i) zLz = zLz + z[i] * Lz[i];
    for (int i = 0; i < {Z}; ++i) lz = lz + l.c[i] * z[i];
    return ((0.5 * zLz + lz) + c) + 0.5 * tr;
    """)
    def step_cost_(L: wp.ref[mat_zz], l: wp.ref[vec_z], c: wp.float64, mu: wp.ref[vec_x],
                   S: wp.ref[mat_xx], K: wp.ref[mat_ux], kv: wp.ref[vec_u],
                   C: wp.ref[mat_uu]) -> wp.float64: ...

    return step_cost_
