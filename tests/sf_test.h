/* A minimal test harness: each RUN prints "PASS name" or "FAIL name"; tests/run.sh counts them.
   Mutable statics are fine here: this is a test program, not the library. */
#ifndef SF_TEST_H
#define SF_TEST_H
#include <math.h>
#include <stdio.h>
#include <string.h>
#include <stdlib.h>

static int sft_failed_cases, sft_passed_cases, sft_case_failed;

#define CHECK(cond)                                                                          \
    do {                                                                                     \
        if (!(cond)) {                                                                       \
            printf("  check failed at %s:%d: %s\n", __FILE__, __LINE__, #cond);              \
            sft_case_failed = 1;                                                             \
        }                                                                                    \
    } while (0)

#define CHECK_NEAR(a, b, tol)                                                                \
    do {                                                                                     \
        double sft_a = (double)(a), sft_b = (double)(b);                                     \
        if (!(fabs(sft_a - sft_b) <= (tol))) {                                               \
            printf("  check failed at %s:%d: %s = %.9g, %s = %.9g (tolerance %g)\n",         \
                   __FILE__, __LINE__, #a, sft_a, #b, sft_b, (double)(tol));                 \
            sft_case_failed = 1;                                                             \
        }                                                                                    \
    } while (0)

#define RUN(fn)                                                                              \
    do {                                                                                     \
        sft_case_failed = 0;                                                                 \
        fn();                                                                                \
        printf("%s %s\n", sft_case_failed ? "FAIL" : "PASS", #fn);                           \
        fflush(stdout);                                                                      \
        if (sft_case_failed) sft_failed_cases++; else sft_passed_cases++;                    \
    } while (0)

#define TEST_MAIN_END() return sft_failed_cases ? 1 : 0

/* Largest |a - b| over n values. */
#if defined(__GNUC__) || defined(__clang__)
__attribute__((unused))
#endif
static double sft_max_diff(const float *a, const float *b, size_t n)
{
    double m = 0;
    size_t i;
    for (i = 0; i < n; i++) {
        double d = fabs((double)a[i] - (double)b[i]);
        if (d > m || d != d) m = d != d ? 1e30 : d;
    }
    return m;
}
/* A growable memory buffer behind the writers' callbacks (sf_write_fn); fail_after > 0 makes
   it refuse a write that would go past that many bytes, to test the writers' error paths. */
typedef struct sft_buf { unsigned char *p; size_t len, cap, fail_after; } sft_buf;
#if defined(__GNUC__) || defined(__clang__)
__attribute__((unused))
#endif
static int sft_buf_write(void *user, const void *data, size_t size)
{
    sft_buf *b = (sft_buf *)user;
    if (b->fail_after > 0 && b->len + size > b->fail_after) return 1;
    if (b->len + size > b->cap) {
        unsigned char *np;
        b->cap = (b->len + size) * 2;
        np = (unsigned char *)realloc(b->p, b->cap);
        if (!np) return 1;
        b->p = np;
    }
    memcpy(b->p + b->len, data, size);
    b->len += size;
    return 0;
}
#ifdef SHAPEFLOW_H
/* Fixture tensor PREFIX.NAME (or NAME when prefix is NULL) of a loaded safetensors file as a
   new leaf (requires_grad rg); NULL, with a line saying so, when missing. */
#if defined(__GNUC__) || defined(__clang__)
__attribute__((unused))
#endif
static sf_tensor *sft_fixture(sf_context *ctx, const sf_safetensors *fx, const char *prefix, const char *name, int rg)
{
    char key[128];
    const sf_st_tensor *e;
    int shape[SF_MAX_DIMS], d;
    sf_tensor *t;
    if (prefix) snprintf(key, sizeof key, "%s.%s", prefix, name);
    else snprintf(key, sizeof key, "%s", name);
    e = sf_safetensors_find(fx, key);
    if (!e) { printf("  fixture %s missing\n", key); return NULL; }
    for (d = 0; d < e->ndim; d++) shape[d] = (int)e->shape[d];
    t = sf_tensor_create(ctx, e->ndim, shape, rg);
    if (t) sf_safetensors_read_f32(ctx, e, t->data, t->size);
    return t;
}
#endif
#endif
