/* conv3d, the fused upconvolution, 3-D pooling and un-pooling, batchnorm: against brute force,
   against un-pool + dense conv, against finite differences and against PyTorch fixtures
   (tools/gen_conv3d_fixtures.py -> tests/fixtures/conv3d.safetensors). */
#define SF_THREADS
#define SHAPEFLOW_IMPLEMENTATION
#include "../shapeflow.h"
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include "sf_test.h"

static sf_context ctx;
static sf_safetensors fx;

static sf_tensor *leaf5(int n, int c, int d, int h, int w, sf_rng *rng)
{
    int shape[5];
    sf_tensor *t;
    size_t i;
    shape[0] = n; shape[1] = c; shape[2] = d; shape[3] = h; shape[4] = w;
    t = sf_tensor_create(&ctx, 5, shape, 1);
    for (i = 0; i < t->size; i++) t->data[i] = 2.0f * sf_rng_uniform(rng) - 1.0f;
    return t;
}
static sf_tensor *leaf1(int n, sf_rng *rng)
{
    sf_tensor *t = sf_tensor_create(&ctx, 1, &n, 1);
    size_t i;
    for (i = 0; i < t->size; i++) t->data[i] = 2.0f * sf_rng_uniform(rng) - 1.0f;
    return t;
}

/* Brute-force "same" convolution in double, and its three gradients for upstream gradient g. */
static void naive_conv(const sf_tensor *x, const sf_tensor *w, const sf_tensor *b, const float *g,
                       double *y, double *dx, double *dw, double *db)
{
    int N = x->shape[0], Ci = x->shape[1], D = x->shape[2], H = x->shape[3], W = x->shape[4];
    int Co = w->shape[0], k = w->shape[2], p = k / 2, n, co, ci, d, h, ww, a, bb, c;
    memset(dx, 0, sizeof(double) * x->size);
    memset(dw, 0, sizeof(double) * w->size);
    memset(db, 0, sizeof(double) * (size_t)Co);
    for (n = 0; n < N; n++)
        for (co = 0; co < Co; co++)
            for (d = 0; d < D; d++)
                for (h = 0; h < H; h++)
                    for (ww = 0; ww < W; ww++) {
                        size_t o = ((((size_t)n * Co + co) * D + d) * H + h) * W + ww;
                        double s = b ? b->data[co] : 0.0;
                        for (ci = 0; ci < Ci; ci++)
                            for (a = 0; a < k; a++)
                                for (bb = 0; bb < k; bb++)
                                    for (c = 0; c < k; c++) {
                                        int id = d + a - p, ih = h + bb - p, iw = ww + c - p;
                                        size_t xi, wi;
                                        if (id < 0 || id >= D || ih < 0 || ih >= H || iw < 0 || iw >= W) continue;
                                        xi = ((((size_t)n * Ci + ci) * D + id) * H + ih) * W + iw;
                                        wi = ((((size_t)co * Ci + ci) * k + a) * k + bb) * k + c;
                                        s += (double)x->data[xi] * w->data[wi];
                                        dx[xi] += (double)g[o] * w->data[wi];
                                        dw[wi] += (double)g[o] * x->data[xi];
                                    }
                        y[o] = s;
                        db[co] += g[o];
                    }
}

static double max_diff_d(const float *a, const double *b, size_t n)
{
    double m = 0;
    size_t i;
    for (i = 0; i < n; i++) { double e = fabs((double)a[i] - b[i]); if (e > m || e != e) m = e != e ? 1e30 : e; }
    return m;
}

/* Against brute force for several kernels, odd grids, and blocks that straddle samples or end
   inside a row (12^3 x 2 samples: 3456 voxels, several blocks on every path). Tolerance: float32
   sums of up to 40 * 125 products of values in [-1, 1] (sums ~ 25) stay within ~1e-4 of the
   double sums. */
static void conv_case(int n, int ci, int co, int d, int h, int w, int k, int with_bias)
{
    sf_rng rng;
    sf_tensor *x, *wt, *b = NULL, *y;
    int wshape[5];
    double *ry, *rdx, *rdw, *rdb;
    float *g;
    sf_tape t;
    size_t i;
    sf_rng_seed(&rng, (uint64_t)(k * 100 + d), 1);
    x = leaf5(n, ci, d, h, w, &rng);
    wshape[0] = co; wshape[1] = ci; wshape[2] = wshape[3] = wshape[4] = k;
    wt = sf_tensor_create(&ctx, 5, wshape, 1);
    for (i = 0; i < wt->size; i++) wt->data[i] = 2.0f * sf_rng_uniform(&rng) - 1.0f;
    if (with_bias) b = leaf1(co, &rng);
    sf_tape_init(&t, &ctx);
    y = sf_conv3d(&t, x, wt, b);
    CHECK(y != NULL);
    if (!y) return;
    g = (float *)malloc(sizeof(float) * y->size);
    ry = (double *)malloc(sizeof(double) * y->size);
    rdx = (double *)malloc(sizeof(double) * x->size);
    rdw = (double *)malloc(sizeof(double) * wt->size);
    rdb = (double *)malloc(sizeof(double) * (size_t)co);
    for (i = 0; i < y->size; i++) g[i] = 2.0f * sf_rng_uniform(&rng) - 1.0f;
    CHECK(sf_backward_from(&t, y, g) == SF_OK);
    naive_conv(x, wt, b, g, ry, rdx, rdw, rdb);
    CHECK(y->shape[1] == co && y->shape[2] == d && y->shape[3] == h && y->shape[4] == w);
    CHECK(max_diff_d(y->data, ry, y->size) < 2e-4);
    CHECK(max_diff_d(x->grad, rdx, x->size) < 2e-4);
    /* dW sums over every voxel: up to 3456 products, ~1e-3 of float32 rounding */
    CHECK(max_diff_d(wt->grad, rdw, wt->size) < 2e-3);
    if (b) CHECK(max_diff_d(b->grad, rdb, (size_t)co) < 2e-3);
    free(g); free(ry); free(rdx); free(rdw); free(rdb);
    sf_tape_release(&t);
    sf_tensor_destroy(x); sf_tensor_destroy(wt); sf_tensor_destroy(b);
}

static void test_conv3d_brute_force(void)
{
    conv_case(2, 3, 4, 5, 6, 7, 1, 1);
    conv_case(2, 3, 4, 5, 6, 7, 3, 1);
    conv_case(1, 2, 3, 5, 4, 3, 5, 0);
    conv_case(2, 3, 2, 7, 5, 6, 7, 1);    /* kernel larger than the grid along w */
    conv_case(2, 3, 5, 12, 12, 12, 5, 1); /* several blocks */
    conv_case(1, 40, 3, 12, 12, 12, 5, 1); /* few outputs: the line kernels, two channel blocks */
    conv_case(2, 3, 64, 5, 6, 7, 3, 1);   /* 64 and 128 outputs: the 6 x 64 tiles */
    conv_case(1, 5, 128, 6, 5, 7, 5, 0);
    conv_case(2, 1, 10, 3, 4, 32, 5, 1);  /* one input channel on lines of 16s: the line kernel, 3 groups of channels */
    conv_case(1, 1, 64, 4, 3, 16, 3, 1);
    conv_case(2, 5, 3, 3, 6, 8, 5, 1);    /* lines of 8, an even count: dW takes two lines a vector */
}

/* The same bits at 1 and 2 threads (the split never changes a sum's order). */
static void test_conv3d_threads_identical(void)
{
    sf_rng rng;
    sf_tensor *x, *wt, *w2, *b, *y1, *y2;
    int wshape[5] = {6, 4, 5, 5, 5}, w2shape[5] = {3, 6, 3, 3, 3}, pass;
    float *out[2], *gx[2], *gw[2];
    sf_thread_pool *pool = sf_thread_pool_create(2);
    size_t i;
    sf_rng_seed(&rng, 77, 1);
    x = leaf5(2, 4, 10, 9, 11, &rng);
    wt = sf_tensor_create(&ctx, 5, wshape, 1);
    for (i = 0; i < wt->size; i++) wt->data[i] = 2.0f * sf_rng_uniform(&rng) - 1.0f;
    w2 = sf_tensor_create(&ctx, 5, w2shape, 1);
    for (i = 0; i < w2->size; i++) w2->data[i] = 2.0f * sf_rng_uniform(&rng) - 1.0f;
    b = leaf1(6, &rng);
    for (pass = 0; pass < 2; pass++) {
        sf_tape t;
        sf_context_set_thread_pool(&ctx, pass ? pool : NULL);
        sf_tape_init(&t, &ctx);
        sf_tensor_zero_grad(x); sf_tensor_zero_grad(wt); sf_tensor_zero_grad(b);
        y1 = sf_upconv3d(&t, x, wt, b);
        y2 = sf_conv3d(&t, y1, w2, NULL);
        y2 = sf_sum(&t, sf_square(&t, y2));
        CHECK(y2 && sf_backward(&t, y2) == SF_OK);
        out[pass] = (float *)malloc(sizeof(float)); out[pass][0] = y2 ? y2->data[0] : 0;
        gx[pass] = (float *)malloc(sizeof(float) * x->size); memcpy(gx[pass], x->grad, sizeof(float) * x->size);
        gw[pass] = (float *)malloc(sizeof(float) * wt->size); memcpy(gw[pass], wt->grad, sizeof(float) * wt->size);
        sf_tape_release(&t);
    }
    sf_context_set_thread_pool(&ctx, NULL);
    CHECK(out[0][0] == out[1][0]);
    CHECK(memcmp(gx[0], gx[1], sizeof(float) * x->size) == 0);
    CHECK(memcmp(gw[0], gw[1], sizeof(float) * wt->size) == 0);
    for (pass = 0; pass < 2; pass++) { free(out[pass]); free(gx[pass]); free(gw[pass]); }
    sf_thread_pool_destroy(pool);
    sf_tensor_destroy(x); sf_tensor_destroy(wt); sf_tensor_destroy(w2); sf_tensor_destroy(b);
}

/* The fused upconvolution equals un-pooling followed by the dense convolution: forward and all
   gradients. Both sum the same non-zero products in float32, in different orders and blockings
   (the dense one also adds exact zeros), so they agree to rounding (1e-5 of O(1) values). */
static void upconv_case(int n, int ci, int co, int d, int h, int w, int k)
{
    sf_rng rng;
    sf_tensor *x, *wt, *b, *ya, *yb;
    int wshape[5];
    float *g, *gx, *gw, *gb, *y0;
    sf_tape t;
    size_t i;
    sf_rng_seed(&rng, (uint64_t)(k * 10 + d), 2);
    x = leaf5(n, ci, d, h, w, &rng);
    wshape[0] = co; wshape[1] = ci; wshape[2] = wshape[3] = wshape[4] = k;
    wt = sf_tensor_create(&ctx, 5, wshape, 1);
    for (i = 0; i < wt->size; i++) wt->data[i] = 2.0f * sf_rng_uniform(&rng) - 1.0f;
    b = leaf1(co, &rng);
    sf_tape_init(&t, &ctx);
    ya = sf_upconv3d(&t, x, wt, b);
    CHECK(ya != NULL);
    if (!ya) return;
    CHECK(ya->shape[2] == 2 * d && ya->shape[3] == 2 * h && ya->shape[4] == 2 * w && ya->shape[1] == co);
    g = (float *)malloc(sizeof(float) * ya->size);
    for (i = 0; i < ya->size; i++) g[i] = 2.0f * sf_rng_uniform(&rng) - 1.0f;
    CHECK(sf_backward_from(&t, ya, g) == SF_OK);
    gx = (float *)malloc(sizeof(float) * x->size); memcpy(gx, x->grad, sizeof(float) * x->size);
    gw = (float *)malloc(sizeof(float) * wt->size); memcpy(gw, wt->grad, sizeof(float) * wt->size);
    gb = (float *)malloc(sizeof(float) * (size_t)co); memcpy(gb, b->grad, sizeof(float) * (size_t)co);
    y0 = (float *)malloc(sizeof(float) * ya->size); memcpy(y0, ya->data, sizeof(float) * ya->size);
    sf_tensor_zero_grad(x); sf_tensor_zero_grad(wt); sf_tensor_zero_grad(b);
    sf_tape_reset(&t);
    yb = sf_conv3d(&t, sf_unpool3d(&t, x), wt, b);
    CHECK(yb && sf_backward_from(&t, yb, g) == SF_OK);
    if (yb) {
        CHECK(sft_max_diff(y0, yb->data, yb->size) < 1e-4);
        CHECK(sft_max_diff(gx, x->grad, x->size) < 1e-4);
        CHECK(sft_max_diff(gw, wt->grad, wt->size) < 1e-3);
        CHECK(sft_max_diff(gb, b->grad, (size_t)co) < 1e-3);
    }
    free(g); free(gx); free(gw); free(gb); free(y0);
    sf_tape_release(&t);
    sf_tensor_destroy(x); sf_tensor_destroy(wt); sf_tensor_destroy(b);
}

static void test_upconv_equals_unpool_conv(void)
{
    upconv_case(2, 3, 4, 3, 4, 5, 5);
    upconv_case(1, 5, 3, 4, 4, 4, 3);
    upconv_case(2, 2, 3, 3, 2, 3, 1);
    upconv_case(2, 4, 6, 6, 6, 6, 5);
    upconv_case(1, 3, 64, 3, 4, 3, 5);    /* 6 x 64 tiles */
    upconv_case(1, 2, 64, 2, 3, 2, 1);    /* k = 1: the classes without taps output the bias */
    upconv_case(2, 4, 3, 3, 4, 8, 5);     /* class lines of 8: dW two lines a vector */
}

/* Against a brute-force pool with the same rule (first maximum in (d, h, w) order wins, NaN wins):
   odd sizes, and a row of 18 outputs (more than one vector of 16) with many ties and a NaN. */
static void test_max_pool3d_brute_force(void)
{
    static const int dims[2][3] = {{5, 4, 7}, {3, 2, 37}};
    int k;
    for (k = 0; k < 2; k++) {
        sf_rng rng;
        sf_tensor *x, *y;
        sf_tape t;
        int n, c, d, h, w, D = dims[k][0], H = dims[k][1], W = dims[k][2], od = D / 2, oh = H / 2, ow = W / 2;
        float *g;
        size_t i;
        double *want = (double *)calloc(2 * 3 * (size_t)D * H * W, sizeof(double));
        sf_rng_seed(&rng, 5, 5 + (uint64_t)k);
        x = leaf5(2, 3, D, H, W, &rng);
        if (k == 1) {
            for (i = 0; i < x->size; i++) x->data[i] = (float)(int)(4.0f * x->data[i]);   /* 9 levels: ties */
            x->data[W + 9] = NAN;
        }
        sf_tape_init(&t, &ctx);
        y = sf_max_pool3d(&t, x);
        CHECK(y && y->shape[2] == od && y->shape[3] == oh && y->shape[4] == ow);
        if (!y) return;
        g = (float *)malloc(sizeof(float) * y->size);
        for (i = 0; i < y->size; i++) g[i] = (float)(i + 1);
        CHECK(sf_backward_from(&t, y, g) == SF_OK);
        for (n = 0; n < 2; n++)
            for (c = 0; c < 3; c++)
                for (d = 0; d < od; d++)
                    for (h = 0; h < oh; h++)
                        for (w = 0; w < ow; w++) {
                            size_t o = ((((size_t)n * 3 + c) * od + d) * oh + h) * ow + w, best = 0;
                            float m = 0.0f;
                            int a, b2, e, first = 1;
                            for (a = 0; a < 2; a++)
                                for (b2 = 0; b2 < 2; b2++)
                                    for (e = 0; e < 2; e++) {
                                        size_t xi = ((((size_t)n * 3 + c) * D + 2 * d + a) * H + 2 * h + b2) * W + 2 * w + e;
                                        float v = x->data[xi];
                                        if (first || v > m || (isnan(v) && !isnan(m))) { m = v; best = xi; first = 0; }
                                    }
                            CHECK(isnan(m) ? isnan(y->data[o]) : y->data[o] == m);
                            want[best] += g[o];
                        }
        CHECK(max_diff_d(x->grad, want, x->size) == 0.0);
        free(g); free(want);
        sf_tape_release(&t);
        sf_tensor_destroy(x);
    }
}

static void test_unpool3d_corner(void)
{
    sf_rng rng;
    sf_tensor *x, *y;
    sf_tape t;
    size_t i, nonzero = 0;
    float *g;
    sf_rng_seed(&rng, 6, 6);
    x = leaf5(2, 2, 2, 3, 2, &rng);
    sf_tape_init(&t, &ctx);
    y = sf_unpool3d(&t, x);
    CHECK(y && y->shape[2] == 4 && y->shape[3] == 6 && y->shape[4] == 4);
    if (!y) return;
    for (i = 0; i < y->size; i++) nonzero += y->data[i] != 0.0f;
    CHECK(nonzero == x->size);
    /* x[1, 1, 1, 2, 1] sits at y[1, 1, 2, 4, 2] */
    CHECK(y->data[((((size_t)1 * 2 + 1) * 4 + 2) * 6 + 4) * 4 + 2] == x->data[((((size_t)1 * 2 + 1) * 2 + 1) * 3 + 2) * 2 + 1]);
    g = (float *)malloc(sizeof(float) * y->size);
    for (i = 0; i < y->size; i++) g[i] = (float)i;
    CHECK(sf_backward_from(&t, y, g) == SF_OK);
    CHECK(x->grad[((((size_t)1 * 2 + 1) * 2 + 1) * 3 + 2) * 2 + 1] == (float)(((((size_t)1 * 2 + 1) * 4 + 2) * 6 + 4) * 4 + 2));
    free(g);
    sf_tape_release(&t);
    sf_tensor_destroy(x);
}

/* --- finite differences ------------------------------------------------------------------------ */
enum { GC_CONV3, GC_CONV5, GC_UPCONV5, GC_UPCONV3, GC_POOL, GC_UNPOOL, GC_BN5_TRAIN, GC_BN2_TRAIN, GC_BN5_EVAL, GC_BN5_LEAKY,
       GC_BN5_EVAL_LEAKY, GC_COUNT };
static const char *gc_names[GC_COUNT] = {"conv3d k3", "conv3d k5", "upconv3d k5", "upconv3d k3", "max_pool3d", "unpool3d",
                                         "batchnorm (N,C,D,H,W) train", "batchnorm (N,F) train", "batchnorm eval",
                                         "batchnorm + leaky ReLU train", "batchnorm + leaky ReLU eval"};
typedef struct { int op; sf_tensor *rm, *rv; } gc_user;

static sf_tensor *gc_build(sf_tape *t, sf_tensor **in, void *user)
{
    gc_user *u = (gc_user *)user;
    sf_batchnorm_options bo;
    memset(&bo, 0, sizeof bo);
    switch (u->op) {
    case GC_CONV3: case GC_CONV5: return sf_conv3d(t, in[0], in[1], in[2]);
    case GC_UPCONV5: case GC_UPCONV3: return sf_upconv3d(t, in[0], in[1], in[2]);
    case GC_POOL: return sf_max_pool3d(t, in[0]);
    case GC_UNPOOL: return sf_unpool3d(t, in[0]);
    case GC_BN5_LEAKY: case GC_BN5_EVAL_LEAKY:
        bo.training = u->op == GC_BN5_LEAKY;
        bo.leaky_relu = 1;
        bo.negative_slope = 0.2f;
        return sf_square(t, sf_batchnorm(t, in[0], in[1], in[2], u->rm, u->rv, &bo));
    case GC_BN5_TRAIN: case GC_BN2_TRAIN:
        bo.training = 1;
        /* a non-linear head, so that the gradient through the batch statistics matters */
        return sf_square(t, sf_batchnorm(t, in[0], in[1], in[2], NULL, NULL, &bo));
    default: return sf_square(t, sf_batchnorm(t, in[0], in[1], in[2], u->rm, u->rv, &bo));
    }
}

static void test_gradcheck_volumetric(void)
{
    int op, failed = 0, i;
    for (op = 0; op < GC_COUNT; op++) {
        sf_rng rng;
        sf_tensor *in[3] = {NULL, NULL, NULL};
        int n = 1, wshape[5];
        gc_user u;
        sf_gradcheck_options o;
        sf_gradcheck_report rep;
        size_t q;
        memset(&u, 0, sizeof u);
        u.op = op;
        sf_rng_seed(&rng, (uint64_t)op, 9);
        switch (op) {
        case GC_CONV3: case GC_CONV5: case GC_UPCONV5: case GC_UPCONV3: {
            int k = op == GC_CONV3 || op == GC_UPCONV3 ? 3 : 5;
            in[0] = leaf5(2, 2, 3, 4, 3, &rng);
            wshape[0] = 3; wshape[1] = 2; wshape[2] = wshape[3] = wshape[4] = k;
            in[1] = sf_tensor_create(&ctx, 5, wshape, 1);
            for (q = 0; q < in[1]->size; q++) in[1]->data[q] = 2.0f * sf_rng_uniform(&rng) - 1.0f;
            in[2] = leaf1(3, &rng);
            n = 3;
            break;
        }
        case GC_POOL:
            /* distinct values 0.03 apart (> 2 x the step): no argmax flips under perturbation */
            in[0] = leaf5(1, 2, 4, 4, 5, &rng);
            for (q = 0; q < in[0]->size; q++) in[0]->data[q] = 0.03f * (float)((q * 37) % in[0]->size) - 1.0f;
            break;
        case GC_UNPOOL: in[0] = leaf5(2, 2, 2, 3, 2, &rng); break;
        case GC_BN5_TRAIN: case GC_BN5_EVAL: case GC_BN5_LEAKY: case GC_BN5_EVAL_LEAKY:
            in[0] = leaf5(2, 3, 2, 3, 2, &rng); in[1] = leaf1(3, &rng); in[2] = leaf1(3, &rng); n = 3;
            if (op == GC_BN5_EVAL || op == GC_BN5_EVAL_LEAKY) {
                u.rm = leaf1(3, &rng);
                u.rv = leaf1(3, &rng);
                for (q = 0; q < 3; q++) u.rv->data[q] = 0.5f + u.rv->data[q] * u.rv->data[q];
            }
            break;
        case GC_BN2_TRAIN: {
            int s2[2] = {5, 4};
            in[0] = sf_tensor_create(&ctx, 2, s2, 1);
            for (q = 0; q < in[0]->size; q++) in[0]->data[q] = 2.0f * sf_rng_uniform(&rng) - 1.0f;
            in[1] = leaf1(4, &rng); in[2] = leaf1(4, &rng); n = 3;
            break;
        }
        }
        memset(&o, 0, sizeof o);
        o.seed = (uint64_t)op;
        /* default tolerances, as for the other ops (see test_tensor.c): O(1) inputs, step 1e-3 */
        if (sf_gradcheck(&ctx, gc_build, &u, in, n, &o, &rep) != SF_OK || rep.failed || rep.checked == 0) {
            printf("  %s: %d of %d failed; worst input %d [%lu]: analytic %.6g numeric %.6g (%s)\n", gc_names[op],
                   rep.failed, rep.checked, rep.worst_input, (unsigned long)rep.worst_index, rep.worst_analytic,
                   rep.worst_numeric, ctx.result ? ctx.message : "");
            failed++;
        }
        for (i = 0; i < 3; i++) sf_tensor_destroy(in[i]);
        sf_tensor_destroy(u.rm); sf_tensor_destroy(u.rv);
    }
    CHECK(failed == 0);
}

/* Bad shapes are errors with a message, not crashes. */
static void test_conv3d_bad_shapes(void)
{
    sf_rng rng;
    sf_tensor *x, *w_even, *w_ci, *y;
    int s_even[5] = {2, 2, 4, 4, 4}, s_ci[5] = {2, 3, 3, 3, 3};
    sf_tape t;
    sf_rng_seed(&rng, 1, 1);
    x = leaf5(1, 2, 3, 3, 3, &rng);
    w_even = sf_tensor_create(&ctx, 5, s_even, 1);
    w_ci = sf_tensor_create(&ctx, 5, s_ci, 1);
    sf_tape_init(&t, &ctx);
    y = sf_conv3d(&t, x, w_even, NULL);
    CHECK(y == NULL && t.error == SF_ERR_SHAPE && strstr(ctx.message, "k odd") != NULL);
    sf_tape_reset(&t);
    y = sf_upconv3d(&t, x, w_ci, NULL);
    CHECK(y == NULL && t.error == SF_ERR_SHAPE);
    sf_tape_reset(&t);
    {
        sf_batchnorm_options bo;
        int s1[2] = {1, 3};
        sf_tensor *one = sf_tensor_create(&ctx, 2, s1, 1);
        memset(&bo, 0, sizeof bo);
        bo.training = 1;
        CHECK(sf_batchnorm(&t, one, NULL, NULL, NULL, NULL, &bo) == NULL && strstr(ctx.message, "more than one") != NULL);
        sf_tape_reset(&t);
        bo.training = 0;
        CHECK(sf_batchnorm(&t, one, NULL, NULL, NULL, NULL, &bo) == NULL && strstr(ctx.message, "running") != NULL);
        sf_tensor_destroy(one);
    }
    sf_tape_release(&t);
    sf_tensor_destroy(x); sf_tensor_destroy(w_even); sf_tensor_destroy(w_ci);
}

/* --- PyTorch fixtures -------------------------------------------------------------------------- */
static sf_tensor *fixture(const char *prefix, const char *name, int rg) { return sft_fixture(&ctx, &fx, prefix, name, rg); }

/* Compares out (or its gradient) with the fixture; tol as explained at the callers. */
static int fixture_close(const char *prefix, const char *name, const float *got, size_t n, double tol)
{
    sf_tensor *want = fixture(prefix, name, 0);
    double e, scale = 1.0;
    size_t i;
    if (!want) return 0;
    for (i = 0; i < want->size; i++) if (fabs(want->data[i]) > scale) scale = fabs(want->data[i]);
    tol *= scale;   /* relative to the largest value when that exceeds 1 */
    e = want->size == n ? sft_max_diff(got, want->data, n) : 1e30;
    sf_tensor_destroy(want);
    if (!(e <= tol)) { printf("  %s.%s: max error %g (tolerance %g)\n", prefix, name, e, tol); return 0; }
    return 1;
}

/* conv3d / upconv3d against torch's conv3d (upconv: zero insertion then conv3d). The weights
   are scaled by 1/sqrt(fan_in), so outputs are O(1) sums of up to 1000 terms; float32 in a
   different order agrees to ~1e-5, dW and db sum over every voxel (O(10) values): 1e-4. */
static void fixture_conv(const char *prefix, int up)
{
    sf_tensor *x = fixture(prefix, "x", 1), *w = fixture(prefix, "w", 1), *b = fixture(prefix, "b", 1), *dy = fixture(prefix, "dy", 0), *y;
    sf_tape t;
    if (!x || !w || !b || !dy) { CHECK(0); return; }
    sf_tape_init(&t, &ctx);
    y = up ? sf_upconv3d(&t, x, w, b) : sf_conv3d(&t, x, w, b);
    CHECK(y && sf_backward_from(&t, y, dy->data) == SF_OK);
    if (y) {
        CHECK(fixture_close(prefix, "y", y->data, y->size, 2e-5));
        CHECK(fixture_close(prefix, "dx", x->grad, x->size, 2e-5));
        CHECK(fixture_close(prefix, "dw", w->grad, w->size, 1e-4));
        CHECK(fixture_close(prefix, "db", b->grad, b->size, 1e-4));
    }
    sf_tape_release(&t);
    sf_tensor_destroy(x); sf_tensor_destroy(w); sf_tensor_destroy(b); sf_tensor_destroy(dy);
}

static void test_conv3d_pytorch(void)
{
    fixture_conv("conv_k1", 0);
    fixture_conv("conv_k3", 0);
    fixture_conv("conv_k5", 0);
    fixture_conv("conv_k5_small", 0);
    fixture_conv("conv_k5_first", 0);
    fixture_conv("upconv_k5", 1);
    fixture_conv("upconv_k5_small", 1);
    fixture_conv("upconv_k3", 1);
}

/* Pooling and un-pooling move values without arithmetic: exact. */
static void test_pool_unpool_pytorch(void)
{
    int k;
    for (k = 0; k < 2; k++) {
        const char *prefix = k ? "unpool" : "maxpool";
        sf_tensor *x = fixture(prefix, "x", 1), *dy = fixture(prefix, "dy", 0), *y;
        sf_tape t;
        if (!x || !dy) { CHECK(0); return; }
        sf_tape_init(&t, &ctx);
        y = k ? sf_unpool3d(&t, x) : sf_max_pool3d(&t, x);
        CHECK(y && sf_backward_from(&t, y, dy->data) == SF_OK);
        if (y) {
            CHECK(fixture_close(prefix, "y", y->data, y->size, 0.0));
            CHECK(fixture_close(prefix, "dx", x->grad, x->size, 0.0));
        }
        sf_tape_release(&t);
        sf_tensor_destroy(x); sf_tensor_destroy(dy);
    }
}

/* BatchNorm against torch in training (batch statistics, running update) and inference.
   Inputs ~N(0.5, 4): y and dx are O(1) and agree to ~1e-5; the running statistics to 1e-6. */
static void test_batchnorm_pytorch(void)
{
    static const char *cases[3] = {"bn3d_train", "bn3d_eval", "bn1d_train"};
    int k;
    for (k = 0; k < 3; k++) {
        const char *prefix = cases[k];
        sf_tensor *x = fixture(prefix, "x", 1), *g = fixture(prefix, "gamma", 1), *b = fixture(prefix, "beta", 1);
        sf_tensor *rm = fixture(prefix, "running_mean_before", 0), *rv = fixture(prefix, "running_var_before", 0);
        sf_tensor *dy = fixture(prefix, "dy", 0), *y;
        sf_batchnorm_options bo;
        sf_tape t;
        if (!x || !g || !b || !rm || !rv || !dy) { CHECK(0); return; }
        memset(&bo, 0, sizeof bo);
        bo.training = k != 1;
        sf_tape_init(&t, &ctx);
        y = sf_batchnorm(&t, x, g, b, rm, rv, &bo);
        CHECK(y && sf_backward_from(&t, y, dy->data) == SF_OK);
        if (y) {
            CHECK(fixture_close(prefix, "y", y->data, y->size, 2e-5));
            CHECK(fixture_close(prefix, "dx", x->grad, x->size, 2e-5));
            CHECK(fixture_close(prefix, "dgamma", g->grad, g->size, 1e-4));
            CHECK(fixture_close(prefix, "dbeta", b->grad, b->size, 1e-4));
            CHECK(fixture_close(prefix, "running_mean", rm->data, rm->size, 1e-6));
            CHECK(fixture_close(prefix, "running_var", rv->data, rv->size, 1e-5));
        }
        sf_tape_release(&t);
        sf_tensor_destroy(x); sf_tensor_destroy(g); sf_tensor_destroy(b); sf_tensor_destroy(rm);
        sf_tensor_destroy(rv); sf_tensor_destroy(dy);
    }
}

static sf_tensor *copy_leaf(const sf_tensor *src)
{
    sf_tensor *t = sf_tensor_create(&ctx, src->ndim, src->shape, 1);
    if (t) memcpy(t->data, src->data, src->size * sizeof(float));
    return t;
}

/* The fused leaky ReLU is the same function as batchnorm followed by sf_leaky_relu, bit for bit
   (forward, every gradient, the running statistics), in training and inference and for one and
   two threads; the grid (9, 11, 13) has channels longer than one summation block (1024 values)
   and not a multiple of 16. */
static void test_batchnorm_fused_leaky(void)
{
    int mode, threads, same = 1;
    for (mode = 0; mode < 2; mode++)
        for (threads = 1; threads <= 2; threads++) {
            sf_rng rng;
            sf_tensor *x[2], *g[2], *b[2], *rm[2], *rv[2], *y[2], *dy;
            sf_thread_pool *pool = threads > 1 ? sf_thread_pool_create(threads) : NULL;
            sf_tape t[2];
            int k;
            size_t q;
            if (pool) sf_context_set_thread_pool(&ctx, pool);
            sf_rng_seed(&rng, 77, 1);
            x[0] = leaf5(2, 3, 9, 11, 13, &rng); g[0] = leaf1(3, &rng); b[0] = leaf1(3, &rng);
            rm[0] = leaf1(3, &rng); rv[0] = leaf1(3, &rng);
            dy = leaf5(2, 3, 9, 11, 13, &rng);
            for (q = 0; q < 3; q++) rv[0]->data[q] = 0.5f + rv[0]->data[q] * rv[0]->data[q];
            x[1] = copy_leaf(x[0]); g[1] = copy_leaf(g[0]); b[1] = copy_leaf(b[0]);
            rm[1] = copy_leaf(rm[0]); rv[1] = copy_leaf(rv[0]);
            for (k = 0; k < 2; k++) {
                sf_batchnorm_options bo;
                sf_tape_init(&t[k], &ctx);
                memset(&bo, 0, sizeof bo);
                bo.training = mode == 0;
                bo.leaky_relu = k == 0;
                bo.negative_slope = 0.2f;
                y[k] = sf_batchnorm(&t[k], x[k], g[k], b[k], rm[k], rv[k], &bo);
                if (k == 1) y[k] = sf_leaky_relu(&t[k], y[k], 0.2f);
                CHECK(y[k] && sf_backward_from(&t[k], y[k], dy->data) == SF_OK);
            }
            same &= memcmp(y[0]->data, y[1]->data, y[0]->size * sizeof(float)) == 0;
            same &= memcmp(x[0]->grad, x[1]->grad, x[0]->size * sizeof(float)) == 0;
            same &= memcmp(g[0]->grad, g[1]->grad, 3 * sizeof(float)) == 0 && memcmp(b[0]->grad, b[1]->grad, 3 * sizeof(float)) == 0;
            same &= memcmp(rm[0]->data, rm[1]->data, 3 * sizeof(float)) == 0 && memcmp(rv[0]->data, rv[1]->data, 3 * sizeof(float)) == 0;
            for (k = 0; k < 2; k++) {
                sf_tape_release(&t[k]);
                sf_tensor_destroy(x[k]); sf_tensor_destroy(g[k]); sf_tensor_destroy(b[k]);
                sf_tensor_destroy(rm[k]); sf_tensor_destroy(rv[k]);
            }
            sf_tensor_destroy(dy);
            if (pool) { sf_context_set_thread_pool(&ctx, NULL); sf_thread_pool_destroy(pool); }
        }
    CHECK(same);
}

/* Short channels ((N, F), and (N, C, 3): fewer than 16 values per sample, which run channel
   blocks of 64 along the features) against a double reference of the batch statistics, the
   fused leaky ReLU, the running statistics and the three gradients of sum(dy * y), in
   training, at one and two threads (bit for bit the same). F = 150 leaves a partial block.
   Tolerance 1e-5 relative to the sizes involved: a handful of float roundings on values O(1). */
static void test_batchnorm_short_channels(void)
{
    int shapes[2][3] = {{5, 150, 1}, {4, 70, 3}}, sh, threads, ok = 1, same = 1;
    for (sh = 0; sh < 2; sh++) {
        int n = shapes[sh][0], C = shapes[sh][1], L = shapes[sh][2], shape[3];
        float *first[4] = {NULL, NULL, NULL, NULL};
        shape[0] = n; shape[1] = C; shape[2] = L;
        for (threads = 1; threads <= 2; threads++) {
            sf_rng rng;
            sf_tensor *x, *g, *b, *rm, *rv, *y;
            sf_thread_pool *pool = threads > 1 ? sf_thread_pool_create(threads) : NULL;
            sf_batchnorm_options bo;
            sf_tape t;
            float *dy, *old;
            int c, i, l, k;
            if (pool) sf_context_set_thread_pool(&ctx, pool);
            sf_rng_seed(&rng, 5 + (uint64_t)sh, 2);
            x = sf_tensor_create(&ctx, L > 1 ? 3 : 2, shape, 1);
            for (k = 0; k < (int)x->size; k++) x->data[k] = 2.0f * sf_rng_uniform(&rng) - 1.0f + 0.01f * (float)(k % C);
            g = leaf1(C, &rng); b = leaf1(C, &rng); rm = leaf1(C, &rng); rv = leaf1(C, &rng);
            for (c = 0; c < C; c++) rv->data[c] = 0.5f + rv->data[c] * rv->data[c];
            old = (float *)malloc(sizeof(float) * 2 * (size_t)C);
            memcpy(old, rm->data, sizeof(float) * (size_t)C);
            memcpy(old + C, rv->data, sizeof(float) * (size_t)C);
            dy = (float *)malloc(sizeof(float) * x->size);
            for (k = 0; k < (int)x->size; k++) dy[k] = 2.0f * sf_rng_uniform(&rng) - 1.0f;
            memset(&bo, 0, sizeof bo);
            bo.training = 1; bo.leaky_relu = 1; bo.negative_slope = 0.2f;
            sf_tape_init(&t, &ctx);
            y = sf_batchnorm(&t, x, g, b, rm, rv, &bo);
            CHECK(y && sf_backward_from(&t, y, dy) == SF_OK);
            for (c = 0; c < C && y && ok; c++) {
                double mean = 0, var = 0, sdz = 0, sdzh = 0, m = (double)n * L, istd;
                for (i = 0; i < n; i++) for (l = 0; l < L; l++) mean += x->data[(i * C + c) * L + l];
                mean /= m;
                for (i = 0; i < n; i++) for (l = 0; l < L; l++) { double d = x->data[(i * C + c) * L + l] - mean; var += d * d; }
                istd = 1.0 / sqrt(var / m + 1e-5);
                for (i = 0; i < n; i++)
                    for (l = 0; l < L; l++) {
                        int q = (i * C + c) * L + l;
                        double h = (x->data[q] - mean) * istd, z = g->data[c] * h + b->data[c], want = z > 0 ? z : 0.2 * z;
                        double dz = z > 0 ? dy[q] : 0.2 * dy[q];
                        ok &= fabs(y->data[q] - want) <= 1e-5 * (1.0 + fabs(want));
                        sdz += dz; sdzh += dz * h;
                    }
                ok &= fabs(b->grad[c] - sdz) <= 1e-5 * m && fabs(g->grad[c] - sdzh) <= 1e-5 * m;
                for (i = 0; i < n; i++)
                    for (l = 0; l < L; l++) {
                        int q = (i * C + c) * L + l;
                        double h = (x->data[q] - mean) * istd, z = g->data[c] * h + b->data[c], dz = z > 0 ? dy[q] : 0.2 * dy[q];
                        double want = g->data[c] * istd * (dz - sdz / m - h * sdzh / m);
                        ok &= fabs(x->grad[q] - want) <= 1e-5 * (1.0 + fabs(g->data[c]) * istd * 4.0);
                    }
                /* momentum 0.1, the unbiased variance */
                ok &= fabs(rm->data[c] - (0.9 * old[c] + 0.1 * mean)) <= 1e-6 * (1.0 + fabs(mean));
                ok &= fabs(rv->data[c] - (0.9 * old[C + c] + 0.1 * var / (m - 1))) <= 1e-6 * (1.0 + old[C + c]);
            }
            {
                float *now[4];
                now[0] = y ? y->data : NULL; now[1] = x->grad; now[2] = g->grad; now[3] = rm->data;
                for (k = 0; k < 4; k++) {
                    size_t bytes = sizeof(float) * (k < 2 ? x->size : (size_t)C);
                    if (!now[k]) { same = 0; continue; }
                    if (threads == 1) { first[k] = (float *)malloc(bytes); memcpy(first[k], now[k], bytes); }
                    else same &= memcmp(first[k], now[k], bytes) == 0;
                }
            }
            sf_tape_release(&t);
            free(dy); free(old);
            sf_tensor_destroy(x); sf_tensor_destroy(g); sf_tensor_destroy(b); sf_tensor_destroy(rm); sf_tensor_destroy(rv);
            if (pool) { sf_context_set_thread_pool(&ctx, NULL); sf_thread_pool_destroy(pool); }
        }
        for (threads = 0; threads < 4; threads++) free(first[threads]);
    }
    CHECK(ok);
    CHECK(same);
}

int main(void)
{
    RUN(test_conv3d_brute_force);
    RUN(test_conv3d_threads_identical);
    RUN(test_upconv_equals_unpool_conv);
    RUN(test_max_pool3d_brute_force);
    RUN(test_unpool3d_corner);
    RUN(test_gradcheck_volumetric);
    RUN(test_conv3d_bad_shapes);
    RUN(test_batchnorm_fused_leaky);
    RUN(test_batchnorm_short_channels);
    if (sf_safetensors_load_file(&ctx, "tests/fixtures/conv3d.safetensors", &fx) != SF_OK) {
        printf("FAIL load_fixtures: %s\n", ctx.message);
        return 1;
    }
    RUN(test_conv3d_pytorch);
    RUN(test_pool_unpool_pytorch);
    RUN(test_batchnorm_pytorch);
    sf_safetensors_free(&fx);
    sf_context_release(&ctx);
    TEST_MAIN_END();
}
