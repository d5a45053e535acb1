/* Base: result codes and messages, the PCG32 stream, the arena, threads and determinism. */
#define SF_THREADS
#define SHAPEFLOW_IMPLEMENTATION
#include "../shapeflow.h"
#include <math.h>
#include <stdio.h>
#include <string.h>
#include <limits.h>
#include "sf_test.h"
#include <stdlib.h>

static sf_context ctx;

static void test_result_names_and_messages(void)
{
    sf_context c = {SF_OK, {0}, NULL, NULL, NULL, 0, NULL, NULL, 0, 0};
    int r;
    for (r = SF_OK; r <= SF_ERR_UNSUPPORTED; r++) CHECK(strncmp(sf_result_name((sf_result)r), "SF_", 3) == 0);
    CHECK(strcmp(sf_result_name(SF_ERR_FORMAT), "SF_ERR_FORMAT") == 0);
    CHECK(sf_error(&c, SF_ERR_RANGE, "value %d of %s", 7, "x") == SF_ERR_RANGE);
    CHECK(c.result == SF_ERR_RANGE && strcmp(c.message, "value 7 of x") == 0);
    sf_clear_error(&c);
    CHECK(c.result == SF_OK && c.message[0] == 0);
}

/* The reference outputs of O'Neill's pcg32-demo, pcg32_srandom_r(&rng, 42u, 54u). */
static void test_pcg32_reference_stream(void)
{
    const uint32_t want[6] = {0xa15c02b7u, 0x7b47f409u, 0xba1d3330u, 0x83d2f293u, 0xbfa4784bu, 0xcbed606eu};
    sf_rng rng;
    int i;
    sf_rng_seed(&rng, 42u, 54u);
    for (i = 0; i < 6; i++) CHECK(sf_rng_u32(&rng) == want[i]);
}

static void test_rng_distributions(void)
{
    sf_rng rng;
    int i, counts[7] = {0}, n = 700000, ok = 1;
    double s = 0, s2 = 0, u, lo = 1, hi = 0;
    sf_rng_seed(&rng, 3, 0);
    for (i = 0; i < n; i++) counts[sf_rng_below(&rng, 7)]++;
    /* each count is Binomial(n, 1/7): sd ~ 293; 5 sd = 1465 */
    for (i = 0; i < 7; i++) ok &= abs(counts[i] - n / 7) < 1465;
    CHECK(ok);
    for (i = 0; i < n; i++) {
        u = sf_rng_uniform(&rng);
        if (u < lo) lo = u;
        if (u > hi) hi = u;
        s += sf_rng_normal(&rng);
        s2 += 0;
    }
    CHECK(lo >= 0.0 && hi < 1.0 && lo < 1e-4 && hi > 1 - 1e-4);
    CHECK(fabs(s / n) < 5.0 / sqrt((double)n));   /* 5 standard errors of the mean */
    s = s2 = 0;
    for (i = 0; i < n; i++) { double g = sf_rng_normal(&rng); s += g; s2 += g * g; }
    CHECK(fabs(s2 / n - 1.0) < 5 * sqrt(2.0 / n));  /* variance: 5 standard errors */
    for (i = 0; i < 1000; i++) { double d = sf_rng_uniform_double(&rng); ok &= d >= 0 && d < 1; }
    CHECK(ok);
}

static void test_arena(void)
{
    sf_arena a;
    void *p, *q;
    int i, aligned = 1;
    memset(&a, 0, sizeof a);
    for (i = 1; i < 200; i++) {
        p = sf_arena_alloc(&a, (size_t)i * 37);
        aligned &= ((uintptr_t)p & 63) == 0;
    }
    CHECK(aligned);
    q = sf_arena_alloc(&a, (size_t)5 << 20); /* bigger than a block: a block of its own */
    CHECK(q != NULL && a.blocks->next != NULL);
    memset(q, 1, (size_t)5 << 20);
    sf_arena_reset(&a);
    CHECK(a.used == 0 && a.blocks && a.blocks->next == NULL && a.blocks->size >= ((size_t)5 << 20));
    CHECK(sf_arena_alloc(&a, SIZE_MAX - 10) == NULL);  /* overflow is refused, not wrapped */
    sf_arena_release(&a);
    CHECK(a.blocks == NULL);
}

static void test_size_overflow_checks(void)
{
    size_t out;
    CHECK(!sf__mul_size(SIZE_MAX / 2, 3, &out));
    CHECK(sf__mul_size(1000, 1000, &out) && out == 1000000);
    CHECK(!sf__add_size(SIZE_MAX, 1, &out));
    CHECK(sf__alloc(&ctx, SIZE_MAX / 4, 8) == NULL && ctx.result == SF_ERR_NOMEM);
}

/* A stand-in for a game engine's job system: runs the tasks in reverse order. */
static void reverse_parallel_for(void *user, int n, sf_task_fn fn, void *arg)
{
    int i;
    (*(int *)user)++;
    for (i = n - 1; i >= 0; i--) fn(arg, i);
}

static void gemm_with(sf_context *c, float *out, const float *a, const float *b, int m, int n, int k)
{
    CHECK(sf_sgemm(c, 0, 1, m, n, k, 1.0f, a, k, b, k, 0.0f, out, n) == SF_OK);
}
/* the same operands as C = A B (b read as k x n) and C += A^T-style layouts: the thin paths */
static void gemm_nn_with(sf_context *c, float *out, const float *a, const float *b, int m, int n, int k)
{
    CHECK(sf_sgemm(c, 0, 0, m, n, k, 1.0f, a, k, b, n, 0.0f, out, n) == SF_OK);
    CHECK(sf_sgemm(c, 0, 0, m, n, k, 0.5f, a, k, b, n, 1.0f, out, n) == SF_OK);
}

static void test_results_independent_of_threads(void)
{
    int m = 300, n = 500, k = 700, calls = 0;
    size_t i;
    float *a = (float *)malloc(sizeof(float) * (size_t)m * k), *b = (float *)malloc(sizeof(float) * (size_t)n * k);
    float *c1 = (float *)malloc(sizeof(float) * (size_t)m * n), *c2 = (float *)malloc(sizeof(float) * (size_t)m * n);
    float *c3 = (float *)malloc(sizeof(float) * (size_t)m * n);
    sf_context serial = {SF_OK, {0}, NULL, NULL, NULL, 0, NULL, NULL, 0, 0}, pooled = serial, hooked = serial;
    sf_thread_pool *pool = sf_thread_pool_create(2);
    sf_rng rng;
    sf_rng_seed(&rng, 11, 0);
    for (i = 0; i < (size_t)m * k; i++) a[i] = sf_rng_normal(&rng);
    for (i = 0; i < (size_t)n * k; i++) b[i] = sf_rng_normal(&rng);
    CHECK(pool && sf_thread_pool_size(pool) == 2);
    sf_context_set_thread_pool(&pooled, pool);
    hooked.parallel_for = reverse_parallel_for;
    hooked.parallel_user = &calls;
    gemm_with(&serial, c1, a, b, m, n, k);
    gemm_with(&pooled, c2, a, b, m, n, k);
    gemm_with(&hooked, c3, a, b, m, n, k);
    CHECK(memcmp(c1, c2, sizeof(float) * (size_t)m * n) == 0);
    CHECK(memcmp(c1, c3, sizeof(float) * (size_t)m * n) == 0);
    CHECK(calls > 0);
    sf_thread_pool_destroy(pool);
    sf_context_release(&serial); sf_context_release(&pooled); sf_context_release(&hooked);
    free(a); free(b); free(c1); free(c2); free(c3);
}

/* Many shapes (one row block, more row blocks than a chunk holds, several column blocks, the
   thin paths: few rows, shallow depth) as C = A B^T and C = A B (with beta 0, then 1), and
   pools of 2, 3 and 4 threads: always the serial result, bit for bit. */
static void test_gemm_shapes_and_pool_sizes(void)
{
    int shapes[9][3] = {{1, 1, 1}, {2100, 20, 5}, {5, 3100, 9}, {57, 33, 1500}, {300, 130, 64}, {3, 8197, 40}, {1, 1000, 3000},
                        {8, 2003, 300}, {1200, 2048, 8}};
    int s, th, bad = 0;
    for (s = 0; s < 18; s++) {
        void (*gemm)(sf_context *, float *, const float *, const float *, int, int, int) = s < 9 ? gemm_with : gemm_nn_with;
        int m = shapes[s % 9][0], n = shapes[s % 9][1], k = shapes[s % 9][2];
        size_t i;
        float *a = (float *)malloc(sizeof(float) * (size_t)m * k), *b = (float *)malloc(sizeof(float) * (size_t)n * k);
        float *c1 = (float *)malloc(sizeof(float) * (size_t)m * n), *c2 = (float *)malloc(sizeof(float) * (size_t)m * n);
        sf_context serial = {SF_OK, {0}, NULL, NULL, NULL, 0, NULL, NULL, 0, 0};
        sf_rng rng;
        sf_rng_seed(&rng, (uint64_t)s, 0);
        for (i = 0; i < (size_t)m * k; i++) a[i] = sf_rng_normal(&rng);
        for (i = 0; i < (size_t)n * k; i++) b[i] = sf_rng_normal(&rng);
        gemm(&serial, c1, a, b, m, n, k);
        for (th = 2; th <= 4; th++) {
            sf_context pooled = {SF_OK, {0}, NULL, NULL, NULL, 0, NULL, NULL, 0, 0};
            sf_thread_pool *pool = sf_thread_pool_create(th);
            sf_context_set_thread_pool(&pooled, pool);
            gemm(&pooled, c2, a, b, m, n, k);
            bad |= memcmp(c1, c2, sizeof(float) * (size_t)m * n) != 0;
            sf_thread_pool_destroy(pool);
            sf_context_release(&pooled);
        }
        sf_context_release(&serial);
        free(a); free(b); free(c1); free(c2);
    }
    CHECK(!bad);
}

/* Every task runs exactly once, also when there are far more tasks than threads. */
static void count_task(void *arg, int task) { ((int *)arg)[task]++; }
static void test_pool_runs_each_task_once(void)
{
    sf_thread_pool *pool = sf_thread_pool_create(2);
    int hits[1000], i, round, ok = 1;
    sf_context c = {SF_OK, {0}, NULL, NULL, NULL, 0, NULL, NULL, 0, 0};
    sf_context_set_thread_pool(&c, pool);
    for (round = 0; round < 50; round++) {
        memset(hits, 0, sizeof hits);
        sf_parallel_run(&c, 1 + round * 19, count_task, hits);
        for (i = 0; i < 1000; i++) ok &= hits[i] == (i < 1 + round * 19);
    }
    CHECK(ok);
    sf_thread_pool_destroy(pool);
}

/* A whole training step gives the same bits with 1 and 2 threads. */
static void train(sf_context *c, float *out_w)
{
    sf_params ps;
    sf_optimizer opt;
    sf_tape t;
    int ws[2] = {64, 96}, xs[2] = {200, 96}, step;
    sf_rng rng;
    sf_tensor *w, *b, *x;
    int bs[1] = {64};
    memset(&ps, 0, sizeof ps);
    sf_rng_seed(&rng, 5, 0);
    w = sf_params_add(c, &ps, "w", 2, ws);
    b = sf_params_add(c, &ps, "b", 1, bs);
    sf_init_he_normal(w, &rng);
    sf_optimizer_init_adam(c, &opt, &ps, NULL);
    sf_tape_init(&t, c);
    for (step = 0; step < 3; step++) {
        sf_tensor *y;
        sf_tape_reset(&t);
        x = sf_tape_tensor(&t, 2, xs);
        sf_init_normal(x, &rng, 0, 1);
        y = sf_mean(&t, sf_square(&t, sf_tanh(&t, sf_linear(&t, x, w, b))));
        sf_params_zero_grad(&ps);
        CHECK(sf_backward(&t, y) == SF_OK);
        sf_optimizer_step(&opt);
    }
    memcpy(out_w, w->data, w->size * sizeof(float));
    sf_tape_release(&t);
    sf_optimizer_release(&opt);
    sf_params_free(&ps);
}

static void test_training_step_independent_of_threads(void)
{
    float w1[64 * 96], w2[64 * 96];
    sf_context c1 = {SF_OK, {0}, NULL, NULL, NULL, 0, NULL, NULL, 0, 0}, c2 = c1;
    sf_thread_pool *pool = sf_thread_pool_create(2);
    sf_context_set_thread_pool(&c2, pool);
    train(&c1, w1);
    train(&c2, w2);
    CHECK(memcmp(w1, w2, sizeof w1) == 0);
    sf_thread_pool_destroy(pool);
    sf_context_release(&c1);
    sf_context_release(&c2);
}

int main(void)
{
    RUN(test_result_names_and_messages);
    RUN(test_pcg32_reference_stream);
    RUN(test_rng_distributions);
    RUN(test_arena);
    RUN(test_size_overflow_checks);
    RUN(test_results_independent_of_threads);
    RUN(test_gemm_shapes_and_pool_sizes);
    RUN(test_pool_runs_each_task_once);
    RUN(test_training_step_independent_of_threads);
    sf_context_release(&ctx);
    TEST_MAIN_END();
}
