/* Tensor & autograd: forward values against brute force, every op's gradient against central
   differences, sgemm against a double-precision reference. */
#define SHAPEFLOW_IMPLEMENTATION
#include "../shapeflow.h"
#include <math.h>
#include <stdio.h>
#include <string.h>
#include <float.h>
#include "sf_test.h"
#include <stdlib.h>

static sf_context ctx;

static sf_tensor *leaf(int ndim, int d0, int d1, int d2, sf_rng *rng, float lo, float hi)
{
    int shape[3];
    sf_tensor *t;
    shape[0] = d0; shape[1] = d1; shape[2] = d2;
    t = sf_tensor_create(&ctx, ndim, shape, 1);
    sf_init_uniform(t, rng, lo, hi);
    return t;
}

/* Values away from 0 (kinks of relu & co sit there): |x| in [0.1, 1]. */
static void away_from_zero(sf_tensor *t)
{
    size_t i;
    for (i = 0; i < t->size; i++) {
        float v = t->data[i];
        t->data[i] = (v < 0 ? -1.0f : 1.0f) * (0.1f + 0.9f * fabsf(v));
    }
}

/* ---------------------------------------------------------------------------------- sgemm */
static void check_gemm(int ta, int tb, int m, int n, int k, float alpha, float beta, int pad)
{
    int lda = (ta ? m : k) + pad, ldb = (tb ? k : n) + pad, ldc = n + pad, i, j, q, bad = 0;
    size_t asz = (size_t)(ta ? k : m) * lda, bsz = (size_t)(tb ? n : k) * ldb, csz = (size_t)m * ldc;
    float *a = (float *)malloc(asz * 4 + 4), *b = (float *)malloc(bsz * 4 + 4), *cmem = (float *)malloc(csz * 4 + 68);
    float *c0 = (float *)malloc(csz * 4 + 4);
    /* C on a 64-byte boundary, as tensors are: large products then take the streaming stores */
    float *c = (float *)((char *)cmem + ((64 - (size_t)((uintptr_t)cmem & 63)) & 63));
    sf_rng rng;
    sf_rng_seed(&rng, (uint64_t)(m * 131 + n * 7 + k), 1);
    for (i = 0; i < (int)asz; i++) a[i] = 2 * sf_rng_uniform(&rng) - 1;
    for (i = 0; i < (int)bsz; i++) b[i] = 2 * sf_rng_uniform(&rng) - 1;
    for (i = 0; i < (int)csz; i++) c[i] = c0[i] = beta == 0.0f ? NAN : 2 * sf_rng_uniform(&rng) - 1;
    CHECK(sf_sgemm(&ctx, ta, tb, m, n, k, alpha, a, lda, b, ldb, beta, c, ldc) == SF_OK);
    for (i = 0; i < m && !bad; i++)
        for (j = 0; j < n && !bad; j++) {
            double s = 0, sabs = 0, ref, got = c[(size_t)i * ldc + j];
            for (q = 0; q < k; q++) {
                double av = ta ? a[(size_t)q * lda + i] : a[(size_t)i * lda + q];
                double bv = tb ? b[(size_t)j * ldb + q] : b[(size_t)q * ldb + j];
                s += av * bv;
                sabs += fabs(av * bv);
            }
            ref = alpha * s + (beta == 0.0f ? 0.0 : beta * c0[(size_t)i * ldc + j]);
            /* float summation of k products: |error| <= k * eps * sum|a b| (Higham's gamma_k),
               plus one rounding each for alpha and beta */
            if (!(fabs(got - ref) <= (k + 2) * FLT_EPSILON * (fabs(alpha) * sabs + fabs(beta) + 1e-30) + 1e-30)) {
                printf("  gemm ta=%d tb=%d m=%d n=%d k=%d: C[%d][%d] = %.9g, want %.9g\n", ta, tb, m, n, k, i, j, got, ref);
                bad = 1;
            }
        }
    /* padding columns of C are never touched */
    for (i = 0; i < m && pad && !bad; i++)
        for (j = n; j < ldc; j++)
            if (memcmp(&c[(size_t)i * ldc + j], &c0[(size_t)i * ldc + j], 4) != 0) bad = 1;
    CHECK(!bad);
    free(a); free(b); free(cmem); free(c0);
}

static void test_sgemm_matches_reference(void)
{
    int ta, tb;
    for (ta = 0; ta < 2; ta++)
        for (tb = 0; tb < 2; tb++) {
            check_gemm(ta, tb, 1, 1, 1, 1.0f, 0.0f, 0);
            check_gemm(ta, tb, 13, 37, 19, 1.0f, 0.0f, 3);
            check_gemm(ta, tb, 29, 65, 401, 0.5f, 1.0f, 0);   /* four B-packing tasks of 128 rows */
            check_gemm(ta, tb, 45, 70, 1400, 0.5f, 1.0f, 2);  /* two KC blocks: C = alpha AB + beta C, then += */
            check_gemm(ta, tb, 45, 70, 1200, 0.5f, 1.0f, 0);  /* one block a little deeper than KC */
            /* a KC block, then a last one deeper than KC (up to KC_MAX): the scratch was sized
               for KC and these depths (FeaStConv's 9 heads x 256 channels = 2304) came out wrong */
            check_gemm(ta, tb, 100, 200, 2304, 1.0f, 0.0f, 0);
            check_gemm(ta, tb, 100, 200, 2049, 0.5f, 1.0f, 1);
            check_gemm(ta, tb, 170, 33, 7, -2.0f, 0.25f, 1);  /* m spans two MC blocks */
            check_gemm(ta, tb, 3, 100, 2, 1.0f, 0.0f, 0);
        }
    check_gemm(0, 0, 2100, 20, 5, 1.0f, 0.0f, 0);   /* more than one MCHUNK of row blocks */
    check_gemm(0, 1, 4, 3100, 9, 1.0f, 0.0f, 2);    /* more than one NC column block */
    check_gemm(0, 0, 5, 6, 0, 1.0f, 0.5f, 0);       /* k = 0: C = beta C */
    /* the thin kernels: few rows of C against three rows of B at a time (with a row left over,
       a depth tail, and the prefetch of the next rows), four rows of C updated together
       (and two alone), three rows of a shallow product per pass (with streaming stores once
       C is larger than 8 MB and aligned; not with a padded row) */
    check_gemm(0, 1, 8, 301, 37, 1.0f, 0.0f, 0);
    check_gemm(0, 1, 6, 1000, 2049, 0.5f, 1.0f, 1);
    check_gemm(0, 0, 8, 1003, 37, 1.0f, 0.5f, 0);
    check_gemm(1, 0, 6, 77, 64, -1.0f, 0.0f, 2);
    check_gemm(0, 0, 301, 8192, 8, 1.0f, 0.0f, 0);
    check_gemm(1, 0, 301, 8192, 8, 1.0f, 0.0f, 0);
    check_gemm(1, 0, 301, 8192, 8, 1.0f, 0.0f, 1);
    check_gemm(0, 0, 10, 70, 7, -1.0f, 2.0f, 3);
    /* depth 8 into a fresh C (the coefficients held in registers) with a column tail */
    check_gemm(0, 0, 31, 200, 8, 1.0f, 0.0f, 3);
    check_gemm(1, 0, 13, 37, 8, -0.5f, 0.0f, 0);
}

/* Zero coefficients are multiplied, not skipped, in every kernel of the thin products (so the
   kernels agree with each other and with BLAS): a zero in A against an infinity in B gives
   NaN in C. Shapes: 8 and 1 rows (four rows of C per pass, one row), and depths 8 and 5 of
   the shallow form (three rows per pass and the rows left over). */
static void test_sgemm_thin_zero_times_inf(void)
{
    int shapes[4][3] = {{8, 40, 12}, {1, 40, 12}, {7, 40, 8}, {7, 40, 5}}, s, i, j, ok = 1;
    for (s = 0; s < 4; s++) {
        int m = shapes[s][0], n = shapes[s][1], k = shapes[s][2];
        float *a = (float *)malloc(sizeof(float) * (size_t)m * k), *b = (float *)malloc(sizeof(float) * (size_t)k * n);
        float *c = (float *)malloc(sizeof(float) * (size_t)m * n);
        for (i = 0; i < m * k; i++) a[i] = 0.5f;
        for (i = 0; i < k * n; i++) b[i] = 0.25f;
        for (i = 0; i < m; i++) a[(size_t)i * k + 1] = 0.0f;   /* A(:, 1) = 0 */
        b[(size_t)1 * n + 3] = INFINITY;                          /* B(1, 3) = inf */
        CHECK(sf_sgemm(&ctx, 0, 0, m, n, k, 1.0f, a, k, b, n, 0.0f, c, n) == SF_OK);
        for (i = 0; i < m; i++)
            for (j = 0; j < n; j++) ok &= j == 3 ? isnan(c[(size_t)i * n + j]) : c[(size_t)i * n + j] == 0.125f * (float)(k - 1);
        free(a); free(b); free(c);
    }
    CHECK(ok);
}

static void test_sgemm_rejects_bad_arguments(void)
{
    float a[4] = {0}, b[4] = {0}, c[4] = {0};
    CHECK(sf_sgemm(&ctx, 0, 0, -1, 2, 2, 1, a, 2, b, 2, 0, c, 2) == SF_ERR_INVALID);
    CHECK(sf_sgemm(&ctx, 0, 0, 2, 2, 2, 1, a, 1, b, 2, 0, c, 2) == SF_ERR_INVALID);
    CHECK(strstr(ctx.message, "leading dimension") != NULL);
}

/* ---------------------------------------------------------------------------------- forward values */
static void test_broadcast_values(void)
{
    sf_tape t;
    sf_rng rng;
    sf_tensor *a, *row, *s, *y;
    int i, j, bad = 0, sh[1] = {4};
    sf_rng_seed(&rng, 1, 1);
    sf_tape_init(&t, &ctx);
    a = leaf(2, 3, 4, 0, &rng, -1, 1);
    row = leaf(1, 4, 0, 0, &rng, 0.5f, 1);
    s = leaf(0, 0, 0, 0, &rng, 0.5f, 1);
    y = sf_div(&t, row, a); /* the smaller operand on the left broadcasts too */
    CHECK(y && y->ndim == 2 && y->shape[0] == 3 && y->shape[1] == 4);
    for (i = 0; y && i < 3; i++)
        for (j = 0; j < 4; j++) bad |= y->data[i * 4 + j] != row->data[j] / a->data[i * 4 + j];
    y = sf_sub(&t, a, s);
    for (i = 0; y && i < 12; i++) bad |= y->data[i] != a->data[i] - s->data[0];
    CHECK(!bad);
    /* (3) does not broadcast against (3, 4): trailing dims must match */
    sh[0] = 3;
    y = sf_add(&t, a, sf_tape_zeros(&t, 1, sh));
    CHECK(y == NULL && t.error == SF_ERR_SHAPE && strstr(ctx.message, "do not broadcast"));
    /* errors are sticky and propagate through NULL */
    CHECK(sf_relu(&t, y) == NULL);
    CHECK(sf_backward(&t, y) == SF_ERR_SHAPE);
    sf_tape_release(&t);
    sf_tensor_destroy(a); sf_tensor_destroy(row); sf_tensor_destroy(s);
}

static void test_shape_op_values(void)
{
    sf_tape t;
    sf_rng rng;
    sf_tensor *x, *y, *parts[3], *cat, *sl, *tr, *r;
    int i, j, k, bad = 0, rs[2] = {-1, 6};
    sf_rng_seed(&rng, 2, 1);
    sf_tape_init(&t, &ctx);
    x = leaf(3, 2, 3, 4, &rng, -1, 1);
    y = sf_sum_axis(&t, x, 1);                      /* (2, 4) */
    CHECK(y && y->ndim == 2 && y->shape[0] == 2 && y->shape[1] == 4);
    for (i = 0; y && i < 2; i++)
        for (k = 0; k < 4; k++) {
            float s = 0;
            for (j = 0; j < 3; j++) s += x->data[(i * 3 + j) * 4 + k];
            bad |= fabsf(y->data[i * 4 + k] - s) > 1e-6f;
        }
    y = sf_mean(&t, x);
    CHECK(y && y->ndim == 0 && y->size == 1);
    parts[0] = x; parts[1] = sf_scale(&t, x, 2.0f); parts[2] = x;
    cat = sf_concat(&t, parts, 3, 2);               /* (2, 3, 12) */
    CHECK(cat && cat->shape[2] == 12);
    for (i = 0; cat && i < 6; i++)
        for (k = 0; k < 4; k++)
            bad |= cat->data[i * 12 + 4 + k] != 2.0f * x->data[i * 4 + k] || cat->data[i * 12 + 8 + k] != x->data[i * 4 + k];
    sl = sf_slice(&t, cat, 2, 4, 4);
    for (i = 0; sl && i < 24; i++) bad |= sl->data[i] != 2.0f * x->data[i];
    r = sf_reshape(&t, x, 2, rs);
    CHECK(r && r->shape[0] == 4 && r->shape[1] == 6 && r->data == x->data);
    tr = sf_transpose(&t, r);
    for (i = 0; tr && i < 4; i++)
        for (j = 0; j < 6; j++) bad |= tr->data[j * 4 + i] != r->data[i * 6 + j];
    CHECK(!bad);
    CHECK(sf_slice(&t, x, 1, 2, 2) == NULL && t.error == SF_ERR_RANGE);
    sf_tape_release(&t);
    sf_tensor_destroy(x);
}

static void test_row_op_values(void)
{
    sf_tape t;
    sf_rng rng;
    sf_tensor *x, *g, *s, *mx, *mn;
    int32_t idx[5] = {3, 0, 3, 1, 2}, seg[5] = {2, 0, 2, 0, 2};
    int i, c, bad = 0;
    sf_rng_seed(&rng, 3, 1);
    sf_tape_init(&t, &ctx);
    x = leaf(2, 5, 3, 0, &rng, -1, 1);
    g = sf_gather_rows(&t, x, idx, 5);
    for (i = 0; g && i < 5; i++)
        for (c = 0; c < 3; c++) bad |= g->data[i * 3 + c] != x->data[idx[i] * 3 + c];
    s = sf_scatter_add_rows(&t, x, idx, 4);
    for (c = 0; s && c < 3; c++) {
        bad |= fabsf(s->data[3 * 3 + c] - (x->data[0 * 3 + c] + x->data[2 * 3 + c])) > 1e-6f;
        bad |= s->data[0 * 3 + c] != x->data[1 * 3 + c];
    }
    mx = sf_segment_max(&t, x, seg, 4);
    mn = sf_segment_mean(&t, x, seg, 4);
    CHECK(mx && mn && mx->shape[0] == 4);
    for (c = 0; mx && mn && c < 3; c++) {
        float m0 = fmaxf(x->data[3 + c], x->data[9 + c]);
        float m2 = fmaxf(fmaxf(x->data[c], x->data[6 + c]), x->data[12 + c]);
        bad |= mx->data[c] != m0 || mx->data[6 + c] != m2;
        bad |= mx->data[3 + c] != 0.0f || mx->data[9 + c] != 0.0f;   /* empty segments give 0 */
        bad |= fabsf(mn->data[6 + c] - (x->data[c] + x->data[6 + c] + x->data[12 + c]) / 3) > 1e-6f;
        bad |= mn->data[3 + c] != 0.0f;
    }
    CHECK(!bad);
    idx[1] = 5;
    CHECK(sf_gather_rows(&t, x, idx, 5) == NULL && t.error == SF_ERR_RANGE);
    CHECK(strstr(ctx.message, "index 5 at position 1") != NULL);
    sf_tape_release(&t);
    sf_tensor_destroy(x);
}

static void test_softmax_values(void)
{
    sf_tape t;
    sf_rng rng;
    sf_tensor *x, *y, *ly;
    int i, j, bad = 0;
    sf_rng_seed(&rng, 4, 1);
    sf_tape_init(&t, &ctx);
    x = leaf(2, 3, 5, 0, &rng, -20, 20);
    x->data[0] = 1000.0f; /* stability: a huge logit must not overflow */
    y = sf_softmax(&t, x, 0, 0.7f);
    ly = sf_log_softmax(&t, x, 0, 0.7f);
    for (j = 0; y && ly && j < 5; j++) {
        double s = 0;
        for (i = 0; i < 3; i++) {
            s += y->data[i * 5 + j];
            bad |= !(fabsf(expf(ly->data[i * 5 + j]) - y->data[i * 5 + j]) < 1e-6f);
        }
        bad |= fabs(s - 1.0) > 1e-6;
    }
    CHECK(!bad);
    CHECK(sf_softmax(&t, x, 0, -1.0f) == NULL && t.error == SF_ERR_RANGE);
    sf_tape_release(&t);
    sf_tensor_destroy(x);
}

/* ---------------------------------------------------------------------------------- gradients */
enum {
    OP_ADD, OP_SUB, OP_MUL, OP_DIV, OP_ADD_ROW, OP_MUL_SCALAR, OP_DIV_ROW_LEFT, OP_SUB_TRAILING2, OP_SCALE,
    OP_MM_NN, OP_MM_TN, OP_MM_NT, OP_MM_TT, OP_LINEAR, OP_LINEAR_NOBIAS, OP_LINEAR_3D,
    OP_SUM, OP_MEAN, OP_SUM_AX0, OP_SUM_AX1, OP_MEAN_AX2, OP_RESHAPE, OP_TRANSPOSE, OP_CONCAT0, OP_CONCAT1,
    OP_SLICE, OP_RELU, OP_LEAKY, OP_ELU, OP_TANH, OP_SIGMOID, OP_EXP, OP_LOG, OP_SQRT, OP_SQUARE,
    OP_SOFTMAX0, OP_SOFTMAX_LAST, OP_LOGSOFTMAX1, OP_L2N, OP_MSE, OP_BCE, OP_GATHER, OP_SCATTER,
    OP_SEGMAX, OP_SEGMEAN, OP_CHAIN, OP_COUNT
};
static const char *op_names[OP_COUNT] = {
    "add", "sub", "mul", "div", "add_row", "mul_scalar", "div_row_left", "sub_trailing2", "scale",
    "matmul_nn", "matmul_tn", "matmul_nt", "matmul_tt", "linear", "linear_nobias", "linear_3d",
    "sum", "mean", "sum_axis0", "sum_axis1", "mean_axis2", "reshape", "transpose", "concat0", "concat1",
    "slice", "relu", "leaky_relu", "elu", "tanh", "sigmoid", "exp", "log", "sqrt", "square",
    "softmax_axis0", "softmax_last", "log_softmax_axis1", "l2_normalize", "mse", "bce_with_logits",
    "gather", "scatter_add", "segment_max", "segment_mean", "chain"};

static sf_tensor *build(sf_tape *t, sf_tensor **in, void *user)
{
    int op = *(int *)user, rs[2] = {6, 4};
    static const int32_t idx[7] = {2, 0, 2, 5, 1, 2, 4};
    static const int32_t seg[6] = {1, 3, 1, 0, 3, 1}; /* segment 2 empty */
    sf_tensor *pair[2];
    switch (op) {
    case OP_ADD: return sf_add(t, in[0], in[1]);
    case OP_SUB: return sf_sub(t, in[0], in[1]);
    case OP_MUL: return sf_mul(t, in[0], in[1]);
    case OP_DIV: return sf_div(t, in[0], in[1]);
    case OP_ADD_ROW: return sf_add(t, in[0], in[1]);
    case OP_MUL_SCALAR: return sf_mul(t, in[0], in[1]);
    case OP_DIV_ROW_LEFT: return sf_div(t, in[1], in[0]);
    case OP_SUB_TRAILING2: return sf_sub(t, in[0], in[1]);
    case OP_SCALE: return sf_scale(t, in[0], -1.7f);
    case OP_MM_NN: return sf_matmul(t, in[0], in[1], 0, 0);
    case OP_MM_TN: return sf_matmul(t, in[0], in[1], 1, 0);
    case OP_MM_NT: return sf_matmul(t, in[0], in[1], 0, 1);
    case OP_MM_TT: return sf_matmul(t, in[0], in[1], 1, 1);
    case OP_LINEAR: case OP_LINEAR_3D: return sf_linear(t, in[0], in[1], in[2]);
    case OP_LINEAR_NOBIAS: return sf_linear(t, in[0], in[1], NULL);
    case OP_SUM: return sf_sum(t, in[0]);
    case OP_MEAN: return sf_mean(t, in[0]);
    case OP_SUM_AX0: return sf_sum_axis(t, in[0], 0);
    case OP_SUM_AX1: return sf_sum_axis(t, in[0], 1);
    case OP_MEAN_AX2: return sf_mean_axis(t, in[0], -1);
    case OP_RESHAPE: return sf_square(t, sf_reshape(t, in[0], 2, rs));
    case OP_TRANSPOSE: return sf_transpose(t, in[0]);
    case OP_CONCAT0: pair[0] = in[0]; pair[1] = in[1]; return sf_concat(t, pair, 2, 0);
    case OP_CONCAT1: pair[0] = in[0]; pair[1] = in[1]; return sf_concat(t, pair, 2, 1);
    case OP_SLICE: return sf_slice(t, in[0], 1, 1, 2);
    case OP_RELU: return sf_relu(t, in[0]);
    case OP_LEAKY: return sf_leaky_relu(t, in[0], 0.2f);
    case OP_ELU: return sf_elu(t, in[0], 1.3f);
    case OP_TANH: return sf_tanh(t, in[0]);
    case OP_SIGMOID: return sf_sigmoid(t, in[0]);
    case OP_EXP: return sf_exp(t, in[0]);
    case OP_LOG: return sf_log(t, in[0]);
    case OP_SQRT: return sf_sqrt(t, in[0]);
    case OP_SQUARE: return sf_square(t, in[0]);
    case OP_SOFTMAX0: return sf_softmax(t, in[0], 0, 1.0f);
    case OP_SOFTMAX_LAST: return sf_softmax(t, in[0], -1, 0.5f);
    case OP_LOGSOFTMAX1: return sf_log_softmax(t, in[0], 1, 2.0f);
    case OP_L2N: return sf_l2_normalize_rows(t, in[0], 0.0f);
    case OP_MSE: return sf_mse(t, in[0], in[1]);
    case OP_BCE: return sf_bce_with_logits(t, in[0], in[1]);
    case OP_GATHER: return sf_gather_rows(t, in[0], idx, 7);
    case OP_SCATTER: return sf_scatter_add_rows(t, in[0], idx, 6);
    case OP_SEGMAX: return sf_segment_max(t, in[0], seg, 4);
    case OP_SEGMEAN: return sf_segment_mean(t, in[0], seg, 4);
    default:
        /* a small network: shared input used twice, so gradients accumulate across branches */
        return sf_mean(t, sf_mul(t, sf_tanh(t, sf_linear(t, in[0], in[1], in[2])), sf_sigmoid(t, sf_linear(t, in[0], in[1], in[2]))));
    }
}

static void test_gradients_of_every_op(void)
{
    int op, i, failed_ops = 0;
    for (op = 0; op < OP_COUNT; op++) {
        sf_tensor *in[3] = {NULL, NULL, NULL};
        int n = 1;
        sf_rng rng;
        sf_gradcheck_options o;
        sf_gradcheck_report rep;
        sf_rng_seed(&rng, (uint64_t)op, 3);
        switch (op) {
        case OP_ADD: case OP_SUB: case OP_MUL: case OP_MSE:
            in[0] = leaf(2, 3, 4, 0, &rng, -1, 1); in[1] = leaf(2, 3, 4, 0, &rng, -1, 1); n = 2; break;
        case OP_DIV: in[0] = leaf(2, 3, 4, 0, &rng, -1, 1); in[1] = leaf(2, 3, 4, 0, &rng, 0.5f, 2); n = 2; break;
        case OP_ADD_ROW: in[0] = leaf(2, 3, 4, 0, &rng, -1, 1); in[1] = leaf(1, 4, 0, 0, &rng, -1, 1); n = 2; break;
        case OP_MUL_SCALAR: in[0] = leaf(2, 3, 4, 0, &rng, -1, 1); in[1] = leaf(0, 0, 0, 0, &rng, -1, 1); n = 2; break;
        case OP_DIV_ROW_LEFT: in[0] = leaf(2, 3, 4, 0, &rng, 0.5f, 2); in[1] = leaf(1, 4, 0, 0, &rng, -1, 1); n = 2; break;
        case OP_SUB_TRAILING2: in[0] = leaf(3, 2, 3, 4, &rng, -1, 1); in[1] = leaf(2, 3, 4, 0, &rng, -1, 1); n = 2; break;
        case OP_MM_NN: in[0] = leaf(2, 3, 5, 0, &rng, -1, 1); in[1] = leaf(2, 5, 4, 0, &rng, -1, 1); n = 2; break;
        case OP_MM_TN: in[0] = leaf(2, 5, 3, 0, &rng, -1, 1); in[1] = leaf(2, 5, 4, 0, &rng, -1, 1); n = 2; break;
        case OP_MM_NT: in[0] = leaf(2, 3, 5, 0, &rng, -1, 1); in[1] = leaf(2, 4, 5, 0, &rng, -1, 1); n = 2; break;
        case OP_MM_TT: in[0] = leaf(2, 5, 3, 0, &rng, -1, 1); in[1] = leaf(2, 4, 5, 0, &rng, -1, 1); n = 2; break;
        case OP_LINEAR: case OP_CHAIN:
            in[0] = leaf(2, 4, 6, 0, &rng, -1, 1); in[1] = leaf(2, 3, 6, 0, &rng, -1, 1); in[2] = leaf(1, 3, 0, 0, &rng, -1, 1); n = 3; break;
        case OP_LINEAR_NOBIAS: in[0] = leaf(2, 4, 6, 0, &rng, -1, 1); in[1] = leaf(2, 3, 6, 0, &rng, -1, 1); n = 2; break;
        case OP_LINEAR_3D:
            in[0] = leaf(3, 2, 3, 6, &rng, -1, 1); in[1] = leaf(2, 5, 6, 0, &rng, -1, 1); in[2] = leaf(1, 5, 0, 0, &rng, -1, 1); n = 3; break;
        case OP_SUM: case OP_MEAN: case OP_SUM_AX0: case OP_SUM_AX1: case OP_MEAN_AX2: case OP_RESHAPE:
            in[0] = leaf(3, 2, 3, 4, &rng, -1, 1); break;
        case OP_TRANSPOSE: in[0] = leaf(2, 3, 5, 0, &rng, -1, 1); break;
        case OP_CONCAT0: in[0] = leaf(2, 2, 4, 0, &rng, -1, 1); in[1] = leaf(2, 3, 4, 0, &rng, -1, 1); n = 2; break;
        case OP_CONCAT1: in[0] = leaf(3, 2, 2, 3, &rng, -1, 1); in[1] = leaf(3, 2, 1, 3, &rng, -1, 1); n = 2; break;
        case OP_SLICE: in[0] = leaf(3, 2, 4, 3, &rng, -1, 1); break;
        case OP_LOG: case OP_SQRT: in[0] = leaf(2, 3, 4, 0, &rng, 0.3f, 2); break;
        case OP_RELU: case OP_LEAKY: case OP_ELU:
            in[0] = leaf(2, 3, 4, 0, &rng, -1, 1); away_from_zero(in[0]); break;
        case OP_SOFTMAX0: case OP_LOGSOFTMAX1: in[0] = leaf(3, 3, 4, 2, &rng, -2, 2); break;
        case OP_SOFTMAX_LAST: case OP_L2N: in[0] = leaf(2, 4, 5, 0, &rng, -2, 2); break;
        case OP_BCE: in[0] = leaf(2, 3, 4, 0, &rng, -4, 4); in[1] = leaf(2, 3, 4, 0, &rng, 0, 1); n = 2; break;
        case OP_GATHER: case OP_SCATTER: in[0] = leaf(2, op == OP_GATHER ? 6 : 7, 3, 0, &rng, -1, 1); break;
        case OP_SEGMAX: {
            /* distinct values spaced 0.05 apart (> 2 x the step), so no tie flips under perturbation */
            size_t q;
            in[0] = leaf(2, 6, 3, 0, &rng, -1, 1);
            for (q = 0; q < in[0]->size; q++) in[0]->data[q] = 0.05f * (float)((q * 7) % in[0]->size) - 0.4f;
            break;
        }
        case OP_SEGMEAN: in[0] = leaf(2, 6, 3, 0, &rng, -1, 1); break;
        default: in[0] = leaf(2, 3, 4, 0, &rng, -1.5f, 1.5f); break;
        }
        memset(&o, 0, sizeof o);
        o.seed = (uint64_t)op;
        /* Default tolerances (atol 1e-3, rtol 1e-2, step 1e-3): the central difference's
           truncation error is O(step^2 f''') ~ 1e-6 for these O(1) inputs, and float rounding of
           the outputs that depend on the perturbed element is ~1e-7 / (2 step) ~ 1e-4; outputs
           that do not depend on it are bit-identical in both evaluations and cancel. */
        if (sf_gradcheck(&ctx, build, &op, in, n, &o, &rep) != SF_OK || rep.failed || rep.checked == 0) {
            printf("  %s: %d of %d failed; worst input %d [%lu]: analytic %.6g numeric %.6g (%s)\n", op_names[op],
                   rep.failed, rep.checked, rep.worst_input, (unsigned long)rep.worst_index, rep.worst_analytic,
                   rep.worst_numeric, ctx.result ? ctx.message : "");
            failed_ops++;
        }
        for (i = 0; i < 3; i++) sf_tensor_destroy(in[i]);
    }
    CHECK(failed_ops == 0);
}

/* The checker itself must catch a wrong gradient. */
static void wrong_backward(sf_tape *t, sf__node *nd)
{
    float *gx = sf__grad(t, nd->in[0]);
    size_t i;
    for (i = 0; i < nd->out->size; i++) gx[i] += 1.1f * nd->out->grad[i] * 2.0f * nd->in[0]->data[i];
}
static sf_tensor *build_wrong(sf_tape *t, sf_tensor **in, void *user)
{
    sf_tensor *y = sf_tape_tensor(t, in[0]->ndim, in[0]->shape);
    size_t i;
    (void)user;
    for (i = 0; i < y->size; i++) y->data[i] = in[0]->data[i] * in[0]->data[i];
    sf__record(t, y, wrong_backward, in[0], NULL, NULL);
    return y;
}
static void test_gradcheck_catches_errors(void)
{
    sf_rng rng;
    sf_tensor *x;
    sf_gradcheck_report rep;
    sf_rng_seed(&rng, 9, 9);
    x = leaf(1, 10, 0, 0, &rng, 0.5f, 1.0f);
    CHECK(sf_gradcheck(&ctx, build_wrong, NULL, &x, 1, NULL, &rep) == SF_OK);
    CHECK(rep.failed == rep.checked && rep.checked == 10);
    sf_tensor_destroy(x);
}

/* Gradients flow only where asked: a leaf without requires_grad records nothing. */
static void test_tape_records_only_when_needed(void)
{
    sf_tape t;
    sf_rng rng;
    int shape[2] = {3, 3};
    sf_tensor *w, *x, *y;
    sf_rng_seed(&rng, 5, 5);
    sf_tape_init(&t, &ctx);
    w = sf_tensor_create(&ctx, 2, shape, 1);
    sf_init_normal(w, &rng, 0, 1);
    x = sf_tape_from(&t, 2, shape, w->data);
    y = sf_relu(&t, sf_matmul(&t, x, x, 0, 0));
    CHECK(t.n_nodes == 0 && !y->requires_grad);
    CHECK(sf_backward(&t, sf_sum(&t, y)) == SF_ERR_INVALID);
    y = sf_sum(&t, sf_matmul(&t, x, w, 0, 0));
    CHECK(t.n_nodes == 2 && y->requires_grad);
    CHECK(sf_backward(&t, y) == SF_OK);
    CHECK(w->grad[0] != 0.0f);
    /* after a reset the arena is reused without growing */
    {
        size_t peak = t.arena.peak;
        int step;
        for (step = 0; step < 5; step++) {
            sf_tape_reset(&t);
            y = sf_sum(&t, sf_matmul(&t, sf_tape_from(&t, 2, shape, w->data), w, 0, 0));
            sf_backward(&t, y);
        }
        CHECK(t.arena.peak == peak && t.arena.blocks && t.arena.blocks->next == NULL);
    }
    sf_tape_release(&t);
    sf_tensor_destroy(w);
}

static void test_reject_bad_shapes(void)
{
    int bad[2] = {3, -1}, big[5] = {1 << 20, 1 << 20, 1 << 20, 1 << 20, 1 << 20};
    CHECK(sf_tensor_create(&ctx, 2, bad, 0) == NULL && ctx.result == SF_ERR_SHAPE);
    CHECK(sf_tensor_create(&ctx, 5, big, 0) == NULL && ctx.result == SF_ERR_NOMEM);
    CHECK(sf_tensor_create(&ctx, 6, big, 0) == NULL && ctx.result == SF_ERR_SHAPE);
}

int main(void)
{
    RUN(test_sgemm_matches_reference);
    RUN(test_sgemm_thin_zero_times_inf);
    RUN(test_sgemm_rejects_bad_arguments);
    RUN(test_broadcast_values);
    RUN(test_shape_op_values);
    RUN(test_row_op_values);
    RUN(test_softmax_values);
    RUN(test_gradients_of_every_op);
    RUN(test_gradcheck_catches_errors);
    RUN(test_tape_records_only_when_needed);
    RUN(test_reject_bad_shapes);
    sf_context_release(&ctx);
    TEST_MAIN_END();
}
