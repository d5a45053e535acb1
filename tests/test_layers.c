/* Layers against PyTorch: forward outputs and input gradients on fixtures written by
   tools/gen_torch_fixtures.py (tests/fixtures/torch_core.safetensors). */
#define SHAPEFLOW_IMPLEMENTATION
#include "../shapeflow.h"
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include "sf_test.h"

static sf_context ctx;
static sf_safetensors fx;

/* A fixture tensor as a leaf that requires grad (NULL if missing). */
static sf_tensor *fixture(const char *name) { return sft_fixture(&ctx, &fx, NULL, name, 1); }

typedef enum { L_LINEAR, L_MM_TN, L_MM_NT, L_SOFTMAX, L_LOGSOFTMAX, L_L2N, L_ELU, L_LEAKY, L_SIGMOID, L_TANH, L_BCE, L_MSE } layer_kind;

/* Compares y and every dx of one fixture case. Tolerance: both sides compute in float32 but
   sum in different orders; for O(1) values over at most ~10 terms the difference stays below
   1e-5 absolute plus 1e-4 relative (about 1000 ulp of headroom). */
static int compare_case(const char *prefix, layer_kind kind, int n_in)
{
    char name[64];
    sf_tensor *x[3] = {NULL, NULL, NULL}, *want_y, *dy, *y = NULL;
    sf_tape t;
    int i, ok = 1;
    size_t q;
    for (i = 0; i < n_in; i++) {
        snprintf(name, sizeof name, "%s.x%d", prefix, i);
        x[i] = fixture(name);
    }
    snprintf(name, sizeof name, "%s.y", prefix);
    want_y = fixture(name);
    snprintf(name, sizeof name, "%s.dy", prefix);
    dy = fixture(name);
    if (!x[0] || !want_y || !dy) return 0;
    sf_tape_init(&t, &ctx);
    switch (kind) {
    case L_LINEAR: y = sf_linear(&t, x[0], x[1], x[2]); break;
    case L_MM_TN: y = sf_matmul(&t, x[0], x[1], 1, 0); break;
    case L_MM_NT: y = sf_matmul(&t, x[0], x[1], 0, 1); break;
    case L_SOFTMAX: y = sf_softmax(&t, x[0], 1, 0.5f); break;
    case L_LOGSOFTMAX: y = sf_log_softmax(&t, x[0], -1, 2.0f); break;
    case L_L2N: y = sf_l2_normalize_rows(&t, x[0], 1e-12f); break;
    case L_ELU: y = sf_elu(&t, x[0], 1.0f); break;
    case L_LEAKY: y = sf_leaky_relu(&t, x[0], 0.2f); break;
    case L_SIGMOID: y = sf_sigmoid(&t, x[0]); break;
    case L_TANH: y = sf_tanh(&t, x[0]); break;
    case L_BCE: y = sf_bce_with_logits(&t, x[0], x[1]); break;
    case L_MSE: y = sf_mse(&t, x[0], x[1]); break;
    }
    if (!y || y->size != want_y->size || sf_backward_from(&t, y, dy->data) != SF_OK) {
        printf("  %s: %s\n", prefix, ctx.message);
        ok = 0;
    }
    for (q = 0; ok && q < y->size; q++)
        if (fabs(y->data[q] - want_y->data[q]) > 1e-5 + 1e-4 * fabs(want_y->data[q])) {
            printf("  %s: y[%lu] = %.8g, PyTorch %.8g\n", prefix, (unsigned long)q, y->data[q], want_y->data[q]);
            ok = 0;
        }
    for (i = 0; ok && i < n_in; i++) {
        sf_tensor *want_dx;
        snprintf(name, sizeof name, "%s.dx%d", prefix, i);
        want_dx = fixture(name);
        if (!want_dx) { ok = 0; break; }
        for (q = 0; q < want_dx->size; q++)
            if (fabs(x[i]->grad[q] - want_dx->data[q]) > 1e-5 + 1e-4 * fabs(want_dx->data[q])) {
                printf("  %s: dx%d[%lu] = %.8g, PyTorch %.8g\n", prefix, i, (unsigned long)q, x[i]->grad[q], want_dx->data[q]);
                ok = 0;
                break;
            }
        sf_tensor_destroy(want_dx);
    }
    sf_tape_release(&t);
    for (i = 0; i < 3; i++) sf_tensor_destroy(x[i]);
    sf_tensor_destroy(want_y);
    sf_tensor_destroy(dy);
    return ok;
}

static void test_linear_vs_torch(void) { CHECK(compare_case("linear", L_LINEAR, 3)); }
static void test_matmul_vs_torch(void) { CHECK(compare_case("matmul_tn", L_MM_TN, 2)); CHECK(compare_case("matmul_nt", L_MM_NT, 2)); }
static void test_softmax_vs_torch(void) { CHECK(compare_case("softmax_ax1_t05", L_SOFTMAX, 1)); }
static void test_log_softmax_vs_torch(void) { CHECK(compare_case("log_softmax_last_t2", L_LOGSOFTMAX, 1)); }
static void test_l2_normalize_vs_torch(void) { CHECK(compare_case("l2norm", L_L2N, 1)); }
static void test_activations_vs_torch(void)
{
    CHECK(compare_case("elu", L_ELU, 1));
    CHECK(compare_case("leaky", L_LEAKY, 1));
    CHECK(compare_case("sigmoid", L_SIGMOID, 1));
    CHECK(compare_case("tanh", L_TANH, 1));
}
static void test_losses_vs_torch(void) { CHECK(compare_case("bce", L_BCE, 2)); CHECK(compare_case("mse", L_MSE, 2)); }

/* Stability at the extremes, where naive formulas overflow. */
static void test_extreme_logits(void)
{
    sf_tape t;
    float xv[4] = {-200.0f, 200.0f, 90.0f, -90.0f}, zv[4] = {0.0f, 1.0f, 0.0f, 1.0f};
    int shape[1] = {4};
    sf_tensor *x, *z, *loss, *s;
    sf_tape_init(&t, &ctx);
    x = sf_tape_from(&t, 1, shape, xv);
    z = sf_tape_from(&t, 1, shape, zv);
    loss = sf_bce_with_logits(&t, x, z);
    /* exact: (0 + 0 + 90 + 90) / 4 up to log1p(e^-90) terms */
    CHECK(loss && fabs(loss->data[0] - 45.0) < 1e-4);
    s = sf_sigmoid(&t, x);
    CHECK(s && s->data[0] >= 0.0f && s->data[0] < 1e-30f && s->data[1] == 1.0f);
    sf_tape_release(&t);
}

int main(void)
{
    if (sf_safetensors_load_file(&ctx, "tests/fixtures/torch_core.safetensors", &fx) != SF_OK) {
        printf("FAIL load_fixtures: %s\n", ctx.message);
        return 1;
    }
    RUN(test_linear_vs_torch);
    RUN(test_matmul_vs_torch);
    RUN(test_softmax_vs_torch);
    RUN(test_log_softmax_vs_torch);
    RUN(test_l2_normalize_vs_torch);
    RUN(test_activations_vs_torch);
    RUN(test_losses_vs_torch);
    RUN(test_extreme_logits);
    sf_safetensors_free(&fx);
    sf_context_release(&ctx);
    TEST_MAIN_END();
}
