/* FFD: the lattice convention, both bases (identity, partition of unity, linear precision,
   Bernstein's jump and the B-spline's continuity), flow fitting, flow files, Sederberg-Parry. */
#define SF_THREADS
#define SHAPEFLOW_IMPLEMENTATION
#include "../shapeflow.h"
#include <math.h>
#include <stdio.h>
#include <string.h>
#include "sf_test.h"
#include <stdlib.h>

static const sf_cube unit_cube = {{-1, -1, -1}, {1, 1, 1}};

static void random_points(float *p, int n, sf_rng *rng, float lo, float hi)
{
    int i;
    for (i = 0; i < 3 * n; i++) p[i] = lo + (hi - lo) * sf_rng_uniform(rng);
}

static void test_weights(void)
{
    sf_context ctx = {0};
    sf_flow_field f;
    sf_rng rng;
    int b, i, q;
    int32_t idx[64];
    float w[64], p[3];
    sf_rng_seed(&rng, 1, 0);
    for (b = 0; b < 2; b++) {
        double worst = 0;
        CHECK(sf_flow_field_alloc(&ctx, &f, 8, &unit_cube, (sf_ffd_basis)b) == SF_OK);
        for (i = 0; i < 1000; i++) {
            double s = 0;
            int n;
            random_points(p, 1, &rng, -1, 1);
            n = sf_ffd_weights(&f, p, idx, w);
            for (q = 0; q < 64; q++) s += w[q];
            if (fabs(s - 1) > worst) worst = fabs(s - 1);
            if (n == 64) {
                /* inside: the stencil is the 4 x 4 x 4 block around the point's cell */
                int a0 = idx[0] / 64, last = idx[63] / 64;
                CHECK(last - a0 == 3);
            }
        }
        CHECK(worst < 1e-6);    /* weights sum to 1 (float rounding of 64 products) */
        /* the convention: the lattice vertex a is at lo + (a + 1/2) h; there s is an integer,
           u = 0 and the B-spline's weights are (1, 4, 1, 0) / 6 */
        p[0] = -1 + 3.5f * 0.25f; p[1] = -1 + 4.5f * 0.25f; p[2] = -1 + 2.5f * 0.25f;
        CHECK(sf_ffd_weights(&f, p, idx, w) == 64);
        CHECK(idx[0] == (2 * 8 + 3) * 8 + 1);
        if (b == SF_FFD_BSPLINE) CHECK_NEAR(w[(1 * 4 + 1) * 4 + 1], (4.0 / 6) * (4.0 / 6) * (4.0 / 6), 1e-6);
        else CHECK_NEAR(w[0], (8.0 / 27) * (8.0 / 27) * (8.0 / 27), 1e-6);   /* t = 1/3: (8,12,6,1)/27 */
        /* near the border the stencil has ghosts */
        p[0] = -0.99f;
        CHECK(sf_ffd_weights(&f, p, idx, w) == 32 && idx[0] == -1);
        p[0] = 50; p[1] = -1e30f;
        CHECK(sf_ffd_weights(&f, p, idx, w) == 0);
        sf_flow_field_free(&f);
    }
    sf_context_release(&ctx);
}

/* Whether the whole 4^3 stencil of x lies in the lattice of [-1, 1]^3 with spacing h. */
static int stencil_inside(const float *x, double h, int R)
{
    int k;
    for (k = 0; k < 3; k++) {
        double s = (x[k] + 1) / h - 0.5;
        if (s < 1 || s >= R - 2) return 0;
    }
    return 1;
}

static void test_identity_constant_linear(void)
{
    sf_context ctx = {0};
    sf_flow_field f;
    sf_rng rng;
    int b, i, a, c, R = 10;
    float p[3000], q[3000];
    sf_rng_seed(&rng, 2, 0);
    random_points(p, 1000, &rng, -1.2f, 1.2f);       /* some outside the cube too */
    for (b = 0; b < 2; b++) {
        double h = 2.0 / R, worst_c = 0, worst_l = 0;
        CHECK(sf_flow_field_alloc(&ctx, &f, R, &unit_cube, (sf_ffd_basis)b) == SF_OK);
        CHECK(sf_ffd_apply(&ctx, &f, p, 1000, q) == SF_OK);
        CHECK(sft_max_diff(p, q, 3000) == 0);        /* zero flow: exactly the identity */
        for (i = 0; i < R * R * R; i++) { f.v[3 * i] = 0.1f; f.v[3 * i + 1] = -0.2f; f.v[3 * i + 2] = 0.3f; }
        CHECK(sf_ffd_apply(&ctx, &f, p, 1000, q) == SF_OK);
        for (i = 0; i < 1000; i++) {
            const float *x = p + 3 * i;
            if (!stencil_inside(x, h, R)) continue;
            worst_c = fmax(worst_c, fabs(q[3 * i] - x[0] - 0.1));
            worst_c = fmax(worst_c, fabs(q[3 * i + 1] - x[1] + 0.2));
            worst_c = fmax(worst_c, fabs(q[3 * i + 2] - x[2] - 0.3));
        }
        CHECK(worst_c < 1e-6);
        /* a linear field on the vertices is reproduced: v(x) = A x */
        for (a = 0; a < R; a++)
            for (c = 0; c < R * R; c++) {
                int bb = c / R, cc = c % R;
                float *v = f.v + 3 * ((a * R + bb) * R + cc);
                double x = -1 + (a + 0.5) * h, y = -1 + (bb + 0.5) * h, z = -1 + (cc + 0.5) * h;
                v[0] = (float)(0.1 * x - 0.05 * z); v[1] = (float)(0.2 * y); v[2] = (float)(0.03 * x + 0.07 * y);
            }
        CHECK(sf_ffd_apply(&ctx, &f, p, 1000, q) == SF_OK);
        for (i = 0; i < 1000; i++) {
            const float *x = p + 3 * i;
            if (!stencil_inside(x, h, R)) continue;
            worst_l = fmax(worst_l, fabs(q[3 * i] - x[0] - (0.1 * x[0] - 0.05 * x[2])));
            worst_l = fmax(worst_l, fabs(q[3 * i + 1] - x[1] - 0.2 * x[1]));
            worst_l = fmax(worst_l, fabs(q[3 * i + 2] - x[2] - (0.03 * x[0] + 0.07 * x[1])));
        }
        CHECK(worst_l < 1e-6);
        sf_flow_field_free(&f);
    }
    sf_context_release(&ctx);
}

/* The displacement of a unit bump on one vertex, just below and just above a lattice-vertex
   plane: the paper's Bernstein reading jumps there, the B-spline does not. Crossing the plane of
   vertex 4 moves the stencil from 2..5 to 3..6, and vertex 5's x weight from 8/27 to 6/27. */
static void test_bernstein_jump_bspline_continuity(void)
{
    sf_context ctx = {0};
    sf_flow_field f;
    int b, R = 8;
    double jump[2];
    for (b = 0; b < 2; b++) {
        float p[6], q[6];
        double h = 2.0 / R, x = -1 + 4.5 * h;        /* the plane through vertex 4 */
        CHECK(sf_flow_field_alloc(&ctx, &f, R, &unit_cube, (sf_ffd_basis)b) == SF_OK);
        f.v[3 * ((5 * R + 4) * R + 4) + 2] = 1;      /* bump at (5, 4, 4) along z */
        p[0] = (float)(x - 1e-4 * h); p[3] = (float)(x + 1e-4 * h);
        p[1] = p[4] = (float)(-1 + 4.3 * h);
        p[2] = p[5] = (float)(-1 + 4.6 * h);
        CHECK(sf_ffd_apply(&ctx, &f, p, 2, q) == SF_OK);
        jump[b] = fabs((q[5] - p[5]) - (q[2] - p[2]));
        sf_flow_field_free(&f);
    }
    printf("  displacement jump across a vertex plane for a unit bump: bspline %.2e, bernstein %.2e\n", jump[0], jump[1]);
    CHECK(jump[SF_FFD_BSPLINE] < 1e-4);             /* continuous: only the 2e-4 h step itself */
    CHECK(jump[SF_FFD_BERNSTEIN] > 5e-3);           /* about 1.5% of the bump, as SPEC.md says */
    sf_context_release(&ctx);
}

/* sf_ffd_apply against the sum over sf_ffd_weights, with ghosts, and with 2 threads. */
static void test_apply_vs_weights_threads(void)
{
    sf_context c1 = {0}, c2 = {0};
    sf_thread_pool *pool = sf_thread_pool_create(2);
    sf_flow_field f;
    sf_rng rng;
    int n = 20000, i, q, k, b;
    float *p = (float *)malloc(sizeof(float) * 3 * n), *q1 = (float *)malloc(sizeof(float) * 3 * n), *q2 = (float *)malloc(sizeof(float) * 3 * n);
    sf_context_set_thread_pool(&c2, pool);
    sf_rng_seed(&rng, 4, 0);
    random_points(p, n, &rng, -1.1f, 1.1f);
    for (b = 0; b < 2; b++) {
        double worst = 0;
        CHECK(sf_flow_field_alloc(&c1, &f, 7, &unit_cube, (sf_ffd_basis)b) == SF_OK);
        for (i = 0; i < 7 * 7 * 7 * 3; i++) f.v[i] = sf_rng_uniform(&rng) - 0.5f;
        CHECK(sf_ffd_apply(&c1, &f, p, n, q1) == SF_OK);
        CHECK(sf_ffd_apply(&c2, &f, p, n, q2) == SF_OK);
        CHECK(memcmp(q1, q2, sizeof(float) * 3 * n) == 0);
        for (i = 0; i < n; i++) {
            int32_t idx[64];
            float w[64];
            double d[3] = {0, 0, 0};
            sf_ffd_weights(&f, p + 3 * i, idx, w);
            for (q = 0; q < 64; q++)
                if (idx[q] >= 0) for (k = 0; k < 3; k++) d[k] += (double)w[q] * f.v[3 * idx[q] + k];
            for (k = 0; k < 3; k++) worst = fmax(worst, fabs(q1[3 * i + k] - p[3 * i + k] - d[k]));
        }
        CHECK(worst < 1e-5);    /* float sums of 64 terms of size <= 0.5 */
        sf_flow_field_free(&f);
    }
    free(p); free(q1); free(q2);
    sf_context_release(&c1);
    sf_context_release(&c2);
    sf_thread_pool_destroy(pool);
}

static void smooth_deformation(const float *p, float *q, int n)
{
    int i;
    for (i = 0; i < n; i++) {
        double x = p[3 * i], y = p[3 * i + 1], z = p[3 * i + 2];
        q[3 * i] = (float)(x + 0.08 * sin(2 * y) + 0.05 * z * z);
        q[3 * i + 1] = (float)(y + 0.06 * cos(1.5 * x) * z);
        q[3 * i + 2] = (float)(z + 0.07 * x * y);
    }
}

/* The fit objective sum_i |p_i + F(v)(p_i) - p'_i|^2 + lambda |v|^2 + mu sum_pairs |v_i - v_j|^2
   computed from sf_ffd_weights in double, with lambda and mu relative to the mean diagonal of
   W'W over the touched vertices, as sf_ffd_fit defines them. */
static double fit_objective(const sf_flow_field *f, const double *v, const float *p, const float *q, int n,
                            double damping, double smoothness, const double *diag_mean)
{
    int R = f->res, i, j, k, a, b, c;
    int32_t idx[64];
    float w[64];
    double obj = 0;
    for (i = 0; i < n; i++) {
        double d[3] = {0, 0, 0};
        sf_ffd_weights(f, p + 3 * i, idx, w);
        for (j = 0; j < 64; j++) if (idx[j] >= 0) for (k = 0; k < 3; k++) d[k] += w[j] * v[3 * idx[j] + k];
        for (k = 0; k < 3; k++) { double e = p[3 * i + k] + d[k] - q[3 * i + k]; obj += e * e; }
    }
    for (i = 0; i < 3 * R * R * R; i++) obj += damping * *diag_mean * v[i] * v[i];
    for (a = 0; a < R; a++) for (b = 0; b < R; b++) for (c = 0; c < R; c++) {
        int x = (a * R + b) * R + c, nb[3], t;
        nb[0] = a + 1 < R ? x + R * R : -1; nb[1] = b + 1 < R ? x + R : -1; nb[2] = c + 1 < R ? x + 1 : -1;
        if (diag_mean[1 + x] == 0) continue;
        for (t = 0; t < 3; t++)
            if (nb[t] >= 0 && diag_mean[1 + nb[t]] != 0)
                for (k = 0; k < 3; k++) { double e = v[3 * x + k] - v[3 * nb[t] + k]; obj += smoothness * *diag_mean * e * e; }
    }
    return obj;
}

/* Smoothness (sf_ffd_fit_options.smoothness): on an under-determined fit (500 points at 16^3,
   ~3000 unknowns) the solution minimizes the smoothed objective (no random perturbation lowers
   it), untouched vertices stay zero, the largest lattice value drops, and fresh points of the
   same deformation are matched better than by Eq. 2 alone. */
static void test_fit_smoothness(void)
{
    sf_context ctx = {0};
    sf_flow_field f;
    sf_ffd_fit_options o;
    sf_ffd_fit_report rep;
    sf_rng rng;
    enum { N = 500, M = 4000, R = 16 };
    float *p = (float *)malloc(sizeof(float) * 3 * M), *q = (float *)malloc(sizeof(float) * 3 * M), *y = (float *)malloc(sizeof(float) * 3 * M);
    double *v = (double *)malloc(sizeof(double) * 3 * R * R * R), *diag = (double *)calloc(1 + R * R * R, sizeof(double));
    double fresh[2], vmax[2], base, worst = 0;
    int s, i, j, k, t, n_act = 0;
    sf_rng_seed(&rng, 8, 0);
    random_points(p, M, &rng, -0.6f, 0.6f);
    smooth_deformation(p, q, M);
    for (s = 0; s < 2; s++) {
        memset(&o, 0, sizeof o);
        o.smoothness = s ? 0.05 : 0;
        o.tolerance = 1e-12; o.max_iterations = 20000;
        CHECK(sf_flow_field_alloc(&ctx, &f, R, &unit_cube, SF_FFD_BSPLINE) == SF_OK);
        CHECK(sf_ffd_fit(&ctx, &f, p, q, N, &o, &rep) == SF_OK);
        CHECK(rep.converged);
        sf_ffd_apply(&ctx, &f, p + 3 * N, M - N, y);          /* the fresh points */
        fresh[s] = 0; vmax[s] = 0;
        for (i = 0; i < M - N; i++) {
            double e2 = 0;
            for (k = 0; k < 3; k++) { double e = y[3 * i + k] - q[3 * (N + i) + k]; e2 += e * e; }
            fresh[s] += sqrt(e2) / (M - N);
        }
        for (i = 0; i < 3 * R * R * R; i++) if (fabs(f.v[i]) > vmax[s]) vmax[s] = fabs(f.v[i]);
        if (s == 1) {
            /* mean diagonal of W'W over the touched vertices; diag[1 + x] marks them */
            int32_t idx[64];
            float w[64];
            for (i = 0; i < N; i++) {
                sf_ffd_weights(&f, p + 3 * i, idx, w);
                for (j = 0; j < 64; j++) if (idx[j] >= 0) diag[1 + idx[j]] += (double)w[j] * w[j];
            }
            for (i = 0; i < R * R * R; i++) if (diag[1 + i] > 0) { diag[0] += diag[1 + i]; n_act++; }
            diag[0] /= n_act;
            for (i = 0; i < 3 * R * R * R; i++) v[i] = f.v[i];
            base = fit_objective(&f, v, p, q, N, 1e-4, 0.05, diag);
            for (t = 0; t < 20; t++) {          /* +- a random direction over the touched vertices */
                double *dv = (double *)malloc(sizeof(double) * 3 * R * R * R), lo, hi;
                for (i = 0; i < 3 * R * R * R; i++) dv[i] = diag[1 + i / 3] > 0 ? 1e-4 * (sf_rng_uniform(&rng) - 0.5) : 0;
                for (i = 0; i < 3 * R * R * R; i++) v[i] = f.v[i] + dv[i];
                hi = fit_objective(&f, v, p, q, N, 1e-4, 0.05, diag);
                for (i = 0; i < 3 * R * R * R; i++) v[i] = f.v[i] - dv[i];
                lo = fit_objective(&f, v, p, q, N, 1e-4, 0.05, diag);
                /* at the minimum both sides rise by the same second-order amount; the first-order
                   (gradient) part is their half difference, which must be tiny next to it */
                if (fabs(hi - lo) / (0.5 * (hi + lo) - base) > worst) worst = fabs(hi - lo) / (0.5 * (hi + lo) - base);
                CHECK(hi > base && lo > base);
                free(dv);
            }
            for (i = 0; i < R * R * R; i++) if (diag[1 + i] == 0) CHECK(f.v[3 * i] == 0 && f.v[3 * i + 1] == 0 && f.v[3 * i + 2] == 0);
        }
        sf_flow_field_free(&f);
    }
    printf("  500 points at 16^3: fresh-point error %.2e (Eq. 2) -> %.2e (smoothness 0.05), largest value %.3f -> %.3f; "
           "gradient / curvature at the solution %.1e\n", fresh[0], fresh[1], vmax[0], vmax[1], worst);
    CHECK(fresh[1] < fresh[0] && vmax[1] < vmax[0]);
    CHECK(worst < 1e-2);            /* float32 rounding of the stored flow; a wrong gradient gives ~1 */
    free(p); free(q); free(y); free(v); free(diag);
    sf_context_release(&ctx);
}

static void test_fit(void)
{
    sf_context ctx = {0};
    sf_thread_pool *pool = sf_thread_pool_create(2);
    sf_flow_field f, g;
    sf_ffd_fit_report rep;
    sf_rng rng;
    int n = 20000, i, b, R = 16, untouched_nonzero = 0, untouched = 0;
    float *p = (float *)malloc(sizeof(float) * 3 * n), *q = (float *)malloc(sizeof(float) * 3 * n);
    double rel[2];
    sf_context_set_thread_pool(&ctx, pool);
    sf_rng_seed(&rng, 5, 0);
    random_points(p, n, &rng, -0.7f, 0.7f);          /* the outer lattice vertices stay untouched */
    smooth_deformation(p, q, n);
    for (b = 0; b < 2; b++) {
        CHECK(sf_flow_field_alloc(&ctx, &f, R, &unit_cube, (sf_ffd_basis)b) == SF_OK);
        CHECK(sf_ffd_fit(&ctx, &f, p, q, n, NULL, &rep) == SF_OK);
        rel[b] = rep.rms_residual / rep.rms_target;
        printf("  %s fit of a smooth deformation, 20k points at %d^3: %d CG iterations, %d active vertices, "
               "rms residual %.2e (%.3f%% of the displacement), max %.2e\n",
               sf_ffd_basis_name((sf_ffd_basis)b), R, rep.iterations, rep.n_active, rep.rms_residual, 100 * rel[b], rep.max_residual);
        CHECK(rep.converged);
        CHECK(rel[b] < 0.01);       /* a smooth field: the lattice represents it to well under 1% */
        {
            /* the vertices no point gives a non-zero weight get exactly zero */
            unsigned char *touched = (unsigned char *)calloc((size_t)R * R * R, 1);
            int32_t idx[64];
            float w[64];
            int j;
            for (i = 0; i < n; i++) {
                sf_ffd_weights(&f, p + 3 * i, idx, w);
                for (j = 0; j < 64; j++) if (idx[j] >= 0 && w[j] != 0) touched[idx[j]] = 1;
            }
            for (i = 0; i < R * R * R; i++)
                if (!touched[i]) {
                    untouched++;
                    if (f.v[3 * i] != 0 || f.v[3 * i + 1] != 0 || f.v[3 * i + 2] != 0) untouched_nonzero++;
                }
            free(touched);
        }
        sf_flow_field_free(&f);
    }
    CHECK(untouched > 0 && untouched_nonzero == 0);
    /* a flow the lattice can represent exactly is recovered to rounding (no damping) */
    {
        sf_ffd_fit_options o;
        memset(&o, 0, sizeof o);
        o.damping = -1;
        o.tolerance = 1e-10;
        CHECK(sf_flow_field_alloc(&ctx, &g, 8, &unit_cube, SF_FFD_BSPLINE) == SF_OK);
        for (i = 0; i < 8 * 8 * 8 * 3; i++) g.v[i] = 0.05f * (sf_rng_uniform(&rng) - 0.5f);
        random_points(p, n, &rng, -1, 1);
        CHECK(sf_ffd_apply(&ctx, &g, p, n, q) == SF_OK);
        CHECK(sf_flow_field_alloc(&ctx, &f, 8, &unit_cube, SF_FFD_BSPLINE) == SF_OK);
        CHECK(sf_ffd_fit(&ctx, &f, p, q, n, &o, &rep) == SF_OK);
        CHECK(rep.n_active == 512);
        CHECK(rep.rms_residual < 1e-4 * rep.rms_target + 1e-7);
        CHECK(sft_max_diff(f.v, g.v, 8 * 8 * 8 * 3) < 1e-4);
        sf_flow_field_free(&f);
        sf_flow_field_free(&g);
    }
    /* 1 vs 2 threads: the same bits (splats by slabs, in a fixed point order) */
    {
        sf_context serial = {0};
        smooth_deformation(p, q, n);
        CHECK(sf_flow_field_alloc(&ctx, &f, R, &unit_cube, SF_FFD_BSPLINE) == SF_OK);
        CHECK(sf_flow_field_alloc(&serial, &g, R, &unit_cube, SF_FFD_BSPLINE) == SF_OK);
        CHECK(sf_ffd_fit(&ctx, &f, p, q, n, NULL, NULL) == SF_OK);
        CHECK(sf_ffd_fit(&serial, &g, p, q, n, NULL, NULL) == SF_OK);
        CHECK(memcmp(f.v, g.v, sizeof(float) * 3 * R * R * R) == 0);
        sf_flow_field_free(&f);
        sf_flow_field_free(&g);
        sf_context_release(&serial);
    }
    CHECK(sf_flow_field_alloc(&ctx, &f, 8, &unit_cube, SF_FFD_BSPLINE) == SF_OK);
    p[4] = NAN;
    CHECK(sf_ffd_fit(&ctx, &f, p, q, n, NULL, &rep) == SF_ERR_INVALID);
    CHECK(sf_ffd_fit(&ctx, &f, p, q, 0, NULL, &rep) == SF_ERR_INVALID);
    sf_flow_field_free(&f);
    free(p); free(q);
    sf_context_release(&ctx);
    sf_thread_pool_destroy(pool);
}


static void test_flow_file(void)
{
    sf_context ctx = {0};
    sf_flow_field f, g;
    sf_cube c = {{-0.3f, 1.25f, 7}, {2.7f, 4.25f, 10}};
    sft_buf b = {NULL, 0, 0, 0};
    int i;
    int shape[4] = {3, 3, 3, 3};
    float vals[81];
    CHECK(sf_flow_field_alloc(&ctx, &f, 3, &c, SF_FFD_BERNSTEIN) == SF_OK);
    for (i = 0; i < 81; i++) f.v[i] = (float)i / 7;
    CHECK(sf_flow_field_save_to_func(&ctx, &f, sft_buf_write, &b) == SF_OK);
    CHECK(sf_flow_field_load_memory(&ctx, b.p, b.len, "mem", &g) == SF_OK);
    CHECK(g.res == 3 && g.basis == SF_FFD_BERNSTEIN && memcmp(f.v, g.v, sizeof vals) == 0);
    CHECK(memcmp(&g.cube, &c, sizeof c) == 0);
    sf_flow_field_free(&g);
    /* written by another tool: no basis (bspline), other spacing in the strings */
    {
        sf_st_write_item it = {"flow", vals, 4, shape};
        const char *meta[4] = {"lo", " -1, -1 ,-1", "hi", "1,1,1"}, *badmeta[4] = {"lo", "-1,-1", "hi", "1,1,1"};
        for (i = 0; i < 81; i++) vals[i] = 0;
        b.len = 0;
        CHECK(sf_safetensors_write_to_func(&ctx, sft_buf_write, &b, &it, 1, meta, 2) == SF_OK);
        CHECK(sf_flow_field_load_memory(&ctx, b.p, b.len, "mem", &g) == SF_OK);
        CHECK(g.basis == SF_FFD_BSPLINE && g.cube.lo[1] == -1 && g.cube.hi[2] == 1);
        sf_flow_field_free(&g);
        b.len = 0;
        CHECK(sf_safetensors_write_to_func(&ctx, sft_buf_write, &b, &it, 1, badmeta, 2) == SF_OK);
        CHECK(sf_flow_field_load_memory(&ctx, b.p, b.len, "mem", &g) == SF_ERR_FORMAT);
        shape[3] = 1; shape[0] = 9;
        b.len = 0;
        CHECK(sf_safetensors_write_to_func(&ctx, sft_buf_write, &b, &it, 1, meta, 2) == SF_OK);
        CHECK(sf_flow_field_load_memory(&ctx, b.p, b.len, "mem", &g) == SF_ERR_SHAPE);
    }
    free(b.p);
    sf_flow_field_free(&f);
    sf_context_release(&ctx);
}

static void test_sederberg_parry(void)
{
    sf_context ctx = {0};
    sf_sp_lattice lat;
    float origin[3] = {0, 0, 0}, axes[3][3] = {{2, 0, 0}, {0, 1, 0}, {0.5f, 0, 1}}, dep[3][3] = {{1, 0, 0}, {0, 1, 0}, {1, 1, 0}};
    float p[3 * 200], q[3 * 200];
    sf_rng rng;
    int i;
    sf_rng_seed(&rng, 9, 0);
    CHECK(sf_sp_lattice_init(&ctx, &lat, 3, 2, 4, origin, (const float(*)[3])axes) == SF_OK);
    for (i = 0; i < 200; i++) {      /* inside the parallelepiped, and a few outside */
        double s = sf_rng_uniform(&rng), t = sf_rng_uniform(&rng), u = sf_rng_uniform(&rng) * 1.2;
        p[3 * i] = (float)(2 * s + 0.5 * u); p[3 * i + 1] = (float)t; p[3 * i + 2] = (float)u;
    }
    CHECK(sf_sp_lattice_deform(&ctx, &lat, p, 200, q) == SF_OK);
    CHECK(sft_max_diff(p, q, 600) < 1e-5);           /* at rest: the identity (linear precision) */
    sf_sp_lattice_free(&lat);
    /* trilinear (degree 1): moving the far corner by d moves the center by d / 8 */
    CHECK(sf_sp_lattice_init(&ctx, &lat, 1, 1, 1, origin, (const float(*)[3])axes) == SF_OK);
    lat.control[7 * 3 + 1] += 0.8f;
    p[0] = 1.25f; p[1] = 0.5f; p[2] = 0.5f;           /* s = t = u = 1/2 */
    p[3] = -1; p[4] = 0; p[5] = 0;                    /* outside: unchanged */
    CHECK(sf_sp_lattice_deform(&ctx, &lat, p, 2, q) == SF_OK);
    CHECK_NEAR(q[1] - p[1], 0.1, 1e-6);
    CHECK_NEAR(q[0], p[0], 1e-6);
    CHECK(q[3] == -1 && q[4] == 0 && q[5] == 0);
    sf_sp_lattice_free(&lat);
    CHECK(sf_sp_lattice_init(&ctx, &lat, 1, 1, 1, origin, (const float(*)[3])dep) == SF_ERR_INVALID);
    CHECK(sf_sp_lattice_init(&ctx, &lat, 0, 1, 1, origin, (const float(*)[3])axes) == SF_ERR_RANGE);
    sf_context_release(&ctx);
}

int main(void)
{
    RUN(test_weights);
    RUN(test_identity_constant_linear);
    RUN(test_bernstein_jump_bspline_continuity);
    RUN(test_apply_vs_weights_threads);
    RUN(test_fit);
    RUN(test_fit_smoothness);
    RUN(test_flow_file);
    RUN(test_sederberg_parry);
    TEST_MAIN_END();
}
