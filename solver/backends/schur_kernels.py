"""OpenCL C source of the implicit-Schur PCG step, written once for any `real` type.

The host prepends `typedef float real;` or `typedef double real;`, and `acc_real`: double
when the device has cl_khr_fp64, else `real`. Buffers hold `real`. As mixed-precision
solvers do, the kernels that run once a step compute in `acc_real` and round only what they
store: V_p and its Cholesky inverse L_p^-1 (cond(V_p) reaches ~3e4 on Ladybug), the 9x9
inverses of S_cc, back-substitution, and the sums over a camera's observations of U, S_cc
and the reduced right-hand side (S_cc and -g_c + W V^-1 g_p cancel), whose per-observation
terms are formed in `real`. On Ladybug in float32, all-float code is 1e-4 .. 1e-3 off;
this is within 1e-5 of a float64 evaluation of the same inputs at every stage
(tests/test_opencl.py). The CG iterations' products and updates compute in `real`; their
dot products sum in `acc_real` (as numpy's float64 sums; it costs nothing measurable).
Layout (row-major):
jc = nobs x 2 x 9, jp = nobs x 2 x 3, r = nobs x 2 in observation order; linv = points x 3 x 3
(L_p^-1 with V_p + D_p^2 = L_p L_p^T); zt = nobs x 3 x 9 (Zt_k = L_p^-1 Jp_k^T Jc_k) in the
camera ordering, so the camera-side kernels stream it, and optionally ztp, the same in the
point ordering, for point_product; jcc and rc = Jc and r copied into the camera ordering by
form_zt (which runs in point order, so only its camera-major writes scatter), for the
per-camera sums; u and m = cameras x 9 x 9. Sums over a point's or a
camera's observations are segmented reductions over precomputed orderings
(point_ptr/point_obs, camera_ptr/camera_obs, the latter sorted by point within each
camera), so no kernel needs float atomics and results do not depend on scheduling.
"""

SCHUR_PCG_SOURCE = r"""
#define CS 9
#define PS 3

/* Per point: V = sum Jp^T Jp + D^2, its inverse Cholesky factor, L^-1 g_p. */
__kernel void eliminate_points(
    const int num_points, __global const int *point_ptr, __global const int *point_obs,
    __global const jac_real *jp, __global const res_real *r, __global const real *dp2,
    __global real *linv, __global real *sgp, __global int *bad)
{
    int p = get_global_id(0);
    if (p >= num_points) return;
    acc_real v[6] = {0, 0, 0, 0, 0, 0};   /* v00 v10 v11 v20 v21 v22 */
    acc_real g[3] = {0, 0, 0};
    for (int t = point_ptr[p]; t < point_ptr[p + 1]; ++t) {
        long k = point_obs[t];
        __global const jac_real *jk = jp + 6 * k;
        acc_real a[6];   /* the blocks rounded to real first: the step of real blocks */
        for (int i = 0; i < 6; ++i) a[i] = (real)jk[i];
        acc_real r0 = (real)r[2 * k], r1 = (real)r[2 * k + 1];
        v[0] += a[0] * a[0] + a[3] * a[3];
        v[1] += a[1] * a[0] + a[4] * a[3];
        v[2] += a[1] * a[1] + a[4] * a[4];
        v[3] += a[2] * a[0] + a[5] * a[3];
        v[4] += a[2] * a[1] + a[5] * a[4];
        v[5] += a[2] * a[2] + a[5] * a[5];
        g[0] += a[0] * r0 + a[3] * r1;
        g[1] += a[1] * r0 + a[4] * r1;
        g[2] += a[2] * r0 + a[5] * r1;
    }
    v[0] += dp2[3 * p];
    v[2] += dp2[3 * p + 1];
    v[5] += dp2[3 * p + 2];
    acc_real l00 = sqrt(v[0]);
    acc_real l10 = v[1] / l00, l20 = v[3] / l00;
    acc_real l11 = sqrt(v[2] - l10 * l10);
    acc_real l21 = (v[4] - l20 * l10) / l11;
    acc_real l22 = sqrt(v[5] - l20 * l20 - l21 * l21);
    acc_real i00 = 1 / l00, i11 = 1 / l11, i22 = 1 / l22;
    acc_real i10 = -l10 * i00 * i11;
    acc_real i21 = -l21 * i11 * i22;
    acc_real i20 = -(l20 * i00 + l21 * i10) * i22;
    __global real *o = linv + 9 * (long)p;
    o[0] = i00; o[1] = 0;   o[2] = 0;
    o[3] = i10; o[4] = i11; o[5] = 0;
    o[6] = i20; o[7] = i21; o[8] = i22;
    __global real *s = sgp + 3 * (long)p;
    s[0] = i00 * g[0];
    s[1] = i10 * g[0] + i11 * g[1];
    s[2] = i20 * g[0] + i21 * g[1] + i22 * g[2];
    if (!(v[0] > 0) || !isfinite((real)i00) || !isfinite((real)i11) || !isfinite((real)i22)
        || !isfinite((real)i10) || !isfinite((real)i21) || !isfinite((real)i20))
        atomic_inc(bad);
}

/* Per position t of the point ordering, k = point_obs[t]: Zt_k = L_p^-1 Jp_k^T Jc_k
   (3 x 9) into zt at k's position zt_slot[t] in the camera ordering (camera-major, so the
   camera-side kernels stream it) and, when ztp is given, into ztp at t (point-major, for
   point_product); Jc_k and r_k are copied to jcc and rc at zt_slot[t] too, for
   camera_system and reduced_rhs. In point order the reads of Jc, Jp, r and L^-1 and the
   ztp writes are sequential (BAL files are point-major): only the camera-major writes
   scatter. */
__kernel void form_zt(
    const int num_obs, __global const int *point_obs, __global const int *pos_point,
    __global const int *zt_slot, __global const jac_real *jc, __global const jac_real *jp,
    __global const res_real *r, __global const real *linv, __global real *zt,
    __global real *ztp, __global real *jcc, __global real *rc)
{
    int t = get_global_id(0);
    if (t >= num_obs) return;
    long k = point_obs[t];
    __global const real *l = linv + 9 * (long)pos_point[t];
    real a[6], c[2 * CS];   /* the blocks rounded to real */
    for (int i = 0; i < 6; ++i) a[i] = jp[6 * k + i];
    for (int j = 0; j < 2 * CS; ++j) c[j] = jc[18 * k + j];
    real b[6];   /* B = L^-1 Jp^T, 3 x 2 */
    for (int i = 0; i < 3; ++i) {
        b[2 * i] = l[3 * i] * a[0] + l[3 * i + 1] * a[1] + l[3 * i + 2] * a[2];
        b[2 * i + 1] = l[3 * i] * a[3] + l[3 * i + 1] * a[4] + l[3 * i + 2] * a[5];
    }
    long slot = zt_slot[t];
    __global real *z = zt + 27 * slot;
    __global real *zp = ztp ? ztp + 27 * (long)t : z;
    for (int j = 0; j < 2 * CS; ++j) jcc[18 * slot + j] = c[j];
    rc[2 * slot] = r[2 * k];
    rc[2 * slot + 1] = r[2 * k + 1];
    for (int i = 0; i < 3; ++i)
        for (int j = 0; j < CS; ++j) {
            real v = b[2 * i] * c[j] + b[2 * i + 1] * c[CS + j];
            z[CS * i + j] = v;
            zp[CS * i + j] = v;
        }
}

/* Work-group sum of each item's v[0..width): the sums end in scratch[0..width).
   Called by every item of the group (barriers). */
void group_sum(__local real *scratch, const real *v, const int width)
{
    int lid = get_local_id(0), size = get_local_size(0);
    barrier(CLK_LOCAL_MEM_FENCE);
    for (int i = 0; i < width; ++i) scratch[width * lid + i] = v[i];
    barrier(CLK_LOCAL_MEM_FENCE);
    for (int step = size / 2; step > 0; step /= 2) {
        if (lid < step)
            for (int i = 0; i < width; ++i)
                scratch[width * lid + i] += scratch[width * (lid + step) + i];
        barrier(CLK_LOCAL_MEM_FENCE);
    }
}

/* Work-group sums of each item's acc_real v[0..width), which every item gets back in v,
   through the host's scratch of 9 reals per item: ACC_WIDTH values a pass, as an acc_real
   may be twice a real. Called by every item of the group (barriers). */
#define ACC_WIDTH ((int)(CS * sizeof(real) / sizeof(acc_real)))
void group_sum_acc(__local real *scratch, acc_real *v, const int width)
{
    __local acc_real *sa = (__local acc_real *)scratch;
    int lid = get_local_id(0), size = get_local_size(0);
    for (int i0 = 0; i0 < width; i0 += ACC_WIDTH) {
        int n = min(ACC_WIDTH, width - i0);
        barrier(CLK_LOCAL_MEM_FENCE);
        for (int i = 0; i < n; ++i) sa[n * lid + i] = v[i0 + i];
        barrier(CLK_LOCAL_MEM_FENCE);
        for (int step = size / 2; step > 0; step /= 2) {
            if (lid < step)
                for (int i = 0; i < n; ++i) sa[n * lid + i] += sa[n * (lid + step) + i];
            barrier(CLK_LOCAL_MEM_FENCE);
        }
        for (int i = 0; i < n; ++i) v[i0 + i] = sa[i];
    }
}

/* One work-group per camera c: U + D_c^2 and the Schur diagonal block
   S_cc = U + D_c^2 - sum over points p of (sum_k Zt_k)^T (sum_k Zt_k), k over the
   observations of c and p (a run: one observation, or several when a camera sees a
   point twice). Items share out the camera's runs; the 45 + 45 lower-triangle sums are
   accumulated and reduced in acc_real (S cancels U against the point terms). jcc is Jc in
   the camera ordering (form_zt's copy). */
__kernel void camera_system(
    __global const int *camera_run_ptr, __global const int *run_ptr,
    __global const real *jcc, __global const real *zt,
    __global const real *dc2, __global real *u, __global real *s, __local real *scratch)
{
    int c = get_group_id(0), lid = get_local_id(0), size = get_local_size(0);
    acc_real acc[90];
    for (int e = 0; e < 90; ++e) acc[e] = 0;
    int lo, hi, stride;
    item_range(camera_run_ptr[c], camera_run_ptr[c + 1], lid, size, &lo, &hi, &stride);
    for (int q = lo; q < hi; q += stride) {
        real zs[27];
        for (int e = 0; e < 27; ++e) zs[e] = 0;
        for (int t = run_ptr[q]; t < run_ptr[q + 1]; ++t) {
            __global const real *a = jcc + 18 * (long)t;
            __global const real *z = zt + 27 * (long)t;
            for (int e = 0; e < 27; ++e) zs[e] += z[e];
            int e = 0;
            for (int i = 0; i < CS; ++i)
                for (int j = 0; j <= i; ++j, ++e)
                    acc[e] += a[i] * a[j] + a[CS + i] * a[CS + j];
        }
        int e = 45;
        for (int i = 0; i < CS; ++i)
            for (int j = 0; j <= i; ++j, ++e)
                acc[e] += zs[i] * zs[j] + zs[CS + i] * zs[CS + j]
                        + zs[2 * CS + i] * zs[2 * CS + j];
    }
    group_sum_acc(scratch, acc, 90);
    for (int e = lid; e < 45; e += size) {
        int i = 0;
        while ((i + 1) * (i + 2) / 2 <= e) ++i;
        int j = e - i * (i + 1) / 2;
        acc_real ue = acc[e] + ((i == j) ? dc2[CS * c + i] : 0);
        __global real *uc = u + 81 * (long)c;
        __global real *sc = s + 81 * (long)c;
        uc[CS * i + j] = ue;
        uc[CS * j + i] = ue;
        sc[CS * i + j] = ue - acc[45 + e];
        sc[CS * j + i] = ue - acc[45 + e];
    }
}

/* One work-group per camera: b_c = sum_k Zt_k^T L_p^-1 g_p - Jc_k^T r_k, the terms in real,
   their sum (which cancels) in acc_real; Jc and r in the camera ordering (jcc, rc). */
__kernel void reduced_rhs(
    __global const int *camera_ptr, __global const int *camera_point,
    __global const real *jcc, __global const real *rc, __global const real *zt,
    __global const real *sgp, __global real *b, __local real *scratch)
{
    int c = get_group_id(0), lid = get_local_id(0), size = get_local_size(0);
    acc_real acc[9] = {0, 0, 0, 0, 0, 0, 0, 0, 0};
    int lo, hi, stride;
    item_range(camera_ptr[c], camera_ptr[c + 1], lid, size, &lo, &hi, &stride);
    for (int t = lo; t < hi; t += stride) {
        __global const real *z = zt + 27 * (long)t;
        __global const real *g = sgp + 3 * (long)camera_point[t];
        __global const real *a = jcc + 18 * (long)t;
        real r0 = rc[2 * (long)t], r1 = rc[2 * (long)t + 1];
        for (int i = 0; i < CS; ++i)
            acc[i] += z[i] * g[0] + z[CS + i] * g[1] + z[2 * CS + i] * g[2]
                    - (a[i] * r0 + a[CS + i] * r1);
    }
    group_sum_acc(scratch, acc, CS);
    if (lid < CS) b[CS * (long)c + lid] = acc[lid];
}

/* Per point: L_p^-1 g_p for a gradient given in g (corrections in mixed precision). */
__kernel void scale_point_gradient(
    const int num_points, __global const real *linv, __global const real *gp,
    __global real *sgp)
{
    int p = get_global_id(0);
    if (p >= num_points) return;
    __global const real *l = linv + 9 * (long)p;
    __global const real *g = gp + 3 * (long)p;
    __global real *s = sgp + 3 * (long)p;
    acc_real g0 = g[0], g1 = g[1], g2 = g[2];
    s[0] = l[0] * g0;
    s[1] = l[3] * g0 + l[4] * g1;
    s[2] = l[6] * g0 + l[7] * g1 + l[8] * g2;
}

/* One work-group per camera: b_c = sum_k Zt_k^T L_p^-1 g_p - g_c for a given gradient. */
__kernel void reduced_rhs_gradient(
    __global const int *camera_ptr, __global const int *camera_point,
    __global const real *zt, __global const real *sgp,
    __global const real *gc, __global real *b, __local real *scratch)
{
    int c = get_group_id(0), lid = get_local_id(0), size = get_local_size(0);
    acc_real acc[9] = {0, 0, 0, 0, 0, 0, 0, 0, 0};
    int lo, hi, stride;
    item_range(camera_ptr[c], camera_ptr[c + 1], lid, size, &lo, &hi, &stride);
    for (int t = lo; t < hi; t += stride) {
        __global const real *z = zt + 27 * (long)t;
        __global const real *g = sgp + 3 * (long)camera_point[t];
        for (int i = 0; i < CS; ++i)
            acc[i] += z[i] * g[0] + z[CS + i] * g[1] + z[2 * CS + i] * g[2];
    }
    group_sum_acc(scratch, acc, CS);
    if (lid < CS) b[CS * (long)c + lid] = acc[lid] - gc[CS * (long)c + lid];
}

/* Per camera: M = S_cc^-1 by Cholesky (L^-T L^-1) in acc_real (cond(S_cc) digits);
   counts blocks that are not SPD. */
__kernel void invert_blocks(
    const int num_cameras, __global const real *s, __global real *m, __global int *bad)
{
    int c = get_global_id(0);
    if (c >= num_cameras) return;
    __global const real *a = s + 81 * (long)c;
    acc_real l[81], li[81];
    int ok = 1;
    for (int j = 0; j < CS; ++j) {
        acc_real d = a[CS * j + j];
        for (int q = 0; q < j; ++q) d -= l[CS * j + q] * l[CS * j + q];
        if (!(d > 0)) { ok = 0; d = 1; }
        acc_real ljj = sqrt(d);
        l[CS * j + j] = ljj;
        for (int i = j + 1; i < CS; ++i) {
            acc_real x = a[CS * i + j];
            for (int q = 0; q < j; ++q) x -= l[CS * i + q] * l[CS * j + q];
            l[CS * i + j] = x / ljj;
        }
    }
    for (int j = 0; j < CS; ++j) {          /* columns of L^-1 by forward substitution */
        for (int i = 0; i < CS; ++i) {
            acc_real x = (i == j) ? 1 : 0;
            for (int q = j; q < i; ++q) x -= l[CS * i + q] * li[CS * q + j];
            li[CS * i + j] = (i < j) ? 0 : x / l[CS * i + i];
        }
    }
    __global real *o = m + 81 * (long)c;
    for (int i = 0; i < CS; ++i)
        for (int j = 0; j < CS; ++j) {
            acc_real x = 0;
            for (int q = (i > j ? i : j); q < CS; ++q) x += li[CS * q + i] * li[CS * q + j];
            o[CS * i + j] = x;
            if (!isfinite((real)x)) ok = 0;
        }
    if (!ok) atomic_inc(bad);
}

/* Per point: w_p = sum_k Zt_k x_c(k) = L_p^-1 (W^T x)_p, over the positions t of the point
   ordering: Zt at zt_slot[t] of the camera-major zt, or at t of a point-major copy
   (zt_slot null). The products accumulate elementwise (27 sums, the 9-term dot products
   formed once at the end): a compiler vectorizes that over the camera parameters, where
   three running dot products compiled to scalar code on PoCL (float32 point_product in a
   3000x600000 solve: 5.8 -> 3.8-4.2 s for 129 calls; float64 unchanged). */
__kernel void point_product(
    const int num_points, __global const int *point_ptr, __global const int *point_camera,
    __global const int *zt_slot, __global const real *zt, __global const real *x,
    __global real *w)
{
    int p = get_global_id(0);
    if (p >= num_points) return;
    real acc[27];
    for (int e = 0; e < 27; ++e) acc[e] = 0;
    for (int t = point_ptr[p]; t < point_ptr[p + 1]; ++t) {
        __global const real *z = zt + 27 * (long)(zt_slot ? zt_slot[t] : t);
        __global const real *xc = x + CS * (long)point_camera[t];
        for (int i = 0; i < PS; ++i)
            for (int j = 0; j < CS; ++j) acc[CS * i + j] += z[CS * i + j] * xc[j];
    }
    for (int i = 0; i < PS; ++i) {
        real s = 0;
        for (int j = 0; j < CS; ++j) s += acc[CS * i + j];
        w[3 * (long)p + i] = s;
    }
}

/* One work-group per camera: y = (U + D^2) x - sum_k Zt_k^T w_p(k), Zt camera-major, and
   xy[c] = x_c . y_c (acc_real), the camera's share of CG's p^T S p. */
__kernel void camera_product(
    __global const int *camera_ptr, __global const int *camera_point,
    __global const real *zt, __global const real *u, __global const real *x,
    __global const real *w, __global real *y, __global acc_real *xy,
    __local real *scratch)
{
    int c = get_group_id(0), lid = get_local_id(0), size = get_local_size(0);
    real acc[9] = {0, 0, 0, 0, 0, 0, 0, 0, 0};
    int lo, hi, stride;
    item_range(camera_ptr[c], camera_ptr[c + 1], lid, size, &lo, &hi, &stride);
    for (int t = lo; t < hi; t += stride) {
        __global const real *z = zt + 27 * (long)t;
        __global const real *wp = w + 3 * (long)camera_point[t];
        real w0 = wp[0], w1 = wp[1], w2 = wp[2];
        for (int i = 0; i < CS; ++i)
            acc[i] += z[i] * w0 + z[CS + i] * w1 + z[2 * CS + i] * w2;
    }
    group_sum(scratch, acc, CS);
    __global const real *xc = x + CS * (long)c;
    if (lid < CS) {
        __global const real *uc = u + 81 * (long)c + CS * lid;
        real hx = 0;
        for (int j = 0; j < CS; ++j) hx += uc[j] * xc[j];
        real yi = hx - scratch[lid];
        y[CS * (long)c + lid] = yi;
        scratch[lid] = yi;
    }
    barrier(CLK_LOCAL_MEM_FENCE);
    if (lid == 0) {
        acc_real d = 0;
        for (int j = 0; j < CS; ++j) d += (acc_real)xc[j] * scratch[j];
        xy[c] = d;
    }
}

/* Per (camera, i): z = M r (block-Jacobi preconditioner). */
__kernel void block_apply(
    const int n, __global const real *m, __global const real *r, __global real *z)
{
    int gid = get_global_id(0);
    if (gid >= n) return;
    int c = gid / CS, i = gid % CS;
    __global const real *row = m + 81 * (long)c + CS * i;
    __global const real *rc = r + CS * (long)c;
    real acc = 0;
    for (int j = 0; j < CS; ++j) acc += row[j] * rc[j];
    z[gid] = acc;
}

/* Per point: d_p = -L_p^-T (w_p + L_p^-1 g_p). */
__kernel void back_substitute(
    const int num_points, __global const real *linv, __global const real *w,
    __global const real *sgp, __global real *dp)
{
    int p = get_global_id(0);
    if (p >= num_points) return;
    __global const real *l = linv + 9 * (long)p;
    acc_real y0 = (acc_real)w[3 * (long)p] + sgp[3 * (long)p];
    acc_real y1 = (acc_real)w[3 * (long)p + 1] + sgp[3 * (long)p + 1];
    acc_real y2 = (acc_real)w[3 * (long)p + 2] + sgp[3 * (long)p + 2];
    dp[3 * (long)p] = -(l[0] * y0 + l[3] * y1 + l[6] * y2);
    dp[3 * (long)p + 1] = -(l[4] * y1 + l[7] * y2);
    dp[3 * (long)p + 2] = -(l[8] * y2);
}

/* One CG iteration's updates, per camera c: x += alpha p, r -= alpha q, z = M r, and
   the work-group's sums of r.r and r.z (acc_real) into partial[2 g], partial[2 g + 1]
   (one launch instead of an update, the preconditioner and two dot products). */
__kernel void cg_update(
    const int num_cameras, const real alpha, __global const real *m,
    __global const real *p, __global const real *q, __global real *x, __global real *r,
    __global real *z, __global acc_real *partial, __local real *scratch)
{
    int c = get_global_id(0);
    acc_real v[2] = {0, 0};
    if (c < num_cameras) {
        long o = CS * (long)c;
        real rc[9];
        for (int i = 0; i < CS; ++i) {
            x[o + i] += alpha * p[o + i];
            rc[i] = r[o + i] - alpha * q[o + i];
            r[o + i] = rc[i];
        }
        __global const real *mc = m + 81 * (long)c;
        for (int i = 0; i < CS; ++i) {
            real zi = 0;
            for (int j = 0; j < CS; ++j) zi += mc[CS * i + j] * rc[j];
            z[o + i] = zi;
            v[0] += (acc_real)rc[i] * rc[i];
            v[1] += (acc_real)rc[i] * zi;
        }
    }
    group_sum_acc(scratch, v, 2);
    if (get_local_id(0) == 0) {
        partial[2 * get_group_id(0)] = v[0];
        partial[2 * get_group_id(0) + 1] = v[1];
    }
}

/* p = z + beta p. */
__kernel void update_p(const int n, const real beta, __global const real *z,
                       __global real *p)
{
    int i = get_global_id(0);
    if (i >= n) return;
    p[i] = z[i] + beta * p[i];
}

/* First stage of a dot product: one acc_real partial sum per work-group (size a power
   of two). */
__kernel void dot_partial(const int n, __global const real *a, __global const real *b,
                          __global acc_real *partial, __local acc_real *scratch)
{
    int lid = get_local_id(0), size = get_local_size(0);
    acc_real acc = 0;
    for (int i = get_global_id(0); i < n; i += get_global_size(0))
        acc += (acc_real)a[i] * b[i];
    scratch[lid] = acc;
    barrier(CLK_LOCAL_MEM_FENCE);
    for (int step = size / 2; step > 0; step /= 2) {
        if (lid < step) scratch[lid] += scratch[lid + step];
        barrier(CLK_LOCAL_MEM_FENCE);
    }
    if (lid == 0) partial[get_group_id(0)] = scratch[0];
}

/* Second stage, one work-group: out[slot + j] = sum over i < count of partial[width i + j],
   for j < width. */
__kernel void sum_partials(const int count, const int width,
                           __global const acc_real *partial, __global acc_real *out,
                           const int slot, __local acc_real *scratch)
{
    int lid = get_local_id(0), size = get_local_size(0);
    for (int j = 0; j < width; ++j) {
        acc_real acc = 0;
        for (int i = lid; i < count; i += size) acc += partial[width * i + j];
        barrier(CLK_LOCAL_MEM_FENCE);
        scratch[lid] = acc;
        barrier(CLK_LOCAL_MEM_FENCE);
        for (int step = size / 2; step > 0; step /= 2) {
            if (lid < step) scratch[lid] += scratch[lid + step];
            barrier(CLK_LOCAL_MEM_FENCE);
        }
        if (lid == 0) out[slot + j] = scratch[0];
    }
}
"""
