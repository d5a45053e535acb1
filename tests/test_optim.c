#define _POSIX_C_SOURCE 200809L
/* Optimizers & checkpoints: update rules against PyTorch, schedules, initializers, safetensors
   reading (an independent writer's file, corrupt files), checkpoint round trips and resume. */
#define SHAPEFLOW_IMPLEMENTATION
#include "../shapeflow.h"
#include <math.h>
#include <stdio.h>
#include <string.h>
#include "sf_test.h"
#include <stdlib.h>
#if defined(__unix__) || defined(__APPLE__)
#include <signal.h>
#include <sys/wait.h>
#include <time.h>
#include <unistd.h>
#define HAVE_FORK 1
#endif

static sf_context ctx;

static const sf_st_tensor *get(const sf_safetensors *st, const char *name)
{
    const sf_st_tensor *e = sf_safetensors_find(st, name);
    if (!e) printf("  missing %s\n", name);
    return e;
}

/* ------------------------------------------------------------------ optimizers vs PyTorch */
static void run_optimizer(const sf_safetensors *fx, const char *name, sf_optimizer_kind kind, float lr, float b1,
                          float wd, int decoupled, float momentum, int nesterov)
{
    float p0[10], tgt[10], c[10], want[10];
    int shape[1] = {10}, step, i;
    char key[64];
    sf_params ps;
    sf_optimizer opt;
    sf_tensor *p;
    memset(&ps, 0, sizeof ps);
    sf_safetensors_read_f32(&ctx, get(fx, "opt.p0"), p0, 10);
    sf_safetensors_read_f32(&ctx, get(fx, "opt.target"), tgt, 10);
    sf_safetensors_read_f32(&ctx, get(fx, "opt.c"), c, 10);
    snprintf(key, sizeof key, "opt.%s.p25", name);
    CHECK(get(fx, key) && sf_safetensors_read_f32(&ctx, get(fx, key), want, 10) == SF_OK);
    p = sf_params_add(&ctx, &ps, "p", 1, shape);
    memcpy(p->data, p0, sizeof p0);
    if (kind == SF_OPTIM_ADAM) {
        sf_adam_options o;
        memset(&o, 0, sizeof o);
        o.lr = lr; o.beta1 = b1; o.weight_decay = wd; o.decoupled = decoupled;
        CHECK(sf_optimizer_init_adam(&ctx, &opt, &ps, &o) == SF_OK);
    } else {
        sf_sgd_options o;
        memset(&o, 0, sizeof o);
        o.lr = lr; o.momentum = momentum; o.weight_decay = wd; o.nesterov = nesterov;
        CHECK(sf_optimizer_init_sgd(&ctx, &opt, &ps, &o) == SF_OK);
    }
    for (step = 0; step < 25; step++) {
        for (i = 0; i < 10; i++) p->grad[i] = 2.0f * c[i] * (p->data[i] - tgt[i]);
        sf_optimizer_step(&opt);
    }
    /* same float32 update formulas, 25 steps: differences are a few ulp of O(1) values; 2e-6 is
       ~20 ulp. A wrong rule (bias correction, decay placement) is off by 1e-3 or more. */
    for (i = 0; i < 10; i++) CHECK_NEAR(p->data[i], want[i], 2e-6);
    sf_optimizer_release(&opt);
    sf_params_free(&ps);
}

static void test_optimizers_vs_torch(void)
{
    sf_safetensors fx;
    if (sf_safetensors_load_file(&ctx, "tests/fixtures/torch_core.safetensors", &fx) != SF_OK) { CHECK(0); return; }
    run_optimizer(&fx, "adam", SF_OPTIM_ADAM, 0.05f, 0.5f, 0, 0, 0, 0);
    run_optimizer(&fx, "adam_wd", SF_OPTIM_ADAM, 0.05f, 0, 0.1f, 0, 0, 0);
    run_optimizer(&fx, "adamw", SF_OPTIM_ADAM, 0.05f, 0, 0.1f, 1, 0, 0);
    run_optimizer(&fx, "sgd_mom", SF_OPTIM_SGD, 0.02f, 0, 0.01f, 0, 0.9f, 0);
    run_optimizer(&fx, "sgd_nesterov", SF_OPTIM_SGD, 0.02f, 0, 0, 0, 0.9f, 1);
    sf_safetensors_free(&fx);
}

static void test_clip_grad_norm_vs_torch(void)
{
    sf_safetensors fx;
    sf_params ps;
    int s1[1] = {7}, s2[2] = {2, 3};
    sf_tensor *a, *b;
    float want1[7], want2[6], norm[1], got;
    int i;
    memset(&ps, 0, sizeof ps);
    if (sf_safetensors_load_file(&ctx, "tests/fixtures/torch_core.safetensors", &fx) != SF_OK) { CHECK(0); return; }
    a = sf_params_add(&ctx, &ps, "a", 1, s1);
    b = sf_params_add(&ctx, &ps, "b", 2, s2);
    sf_safetensors_read_f32(&ctx, get(&fx, "clip.g1"), a->grad, 7);
    sf_safetensors_read_f32(&ctx, get(&fx, "clip.g2"), b->grad, 6);
    sf_safetensors_read_f32(&ctx, get(&fx, "clip.g1_clipped"), want1, 7);
    sf_safetensors_read_f32(&ctx, get(&fx, "clip.g2_clipped"), want2, 6);
    sf_safetensors_read_f32(&ctx, get(&fx, "clip.norm"), norm, 1);
    got = sf_clip_grad_norm(&ps, 1.5f);
    CHECK_NEAR(got, norm[0], 1e-5 * norm[0]);  /* a norm of ~10 values: float rounding only */
    for (i = 0; i < 7; i++) CHECK_NEAR(a->grad[i], want1[i], 1e-6);
    for (i = 0; i < 6; i++) CHECK_NEAR(b->grad[i], want2[i], 1e-6);
    /* already small: untouched */
    CHECK(sf_clip_grad_norm(&ps, 100.0f) < 1.5001f && a->grad[0] == want1[0]);
    sf_params_free(&ps);
    sf_safetensors_free(&fx);
}

static void test_lr_schedule(void)
{
    sf_lr_schedule s;
    memset(&s, 0, sizeof s);
    CHECK(sf_lr_schedule_at(&s, 3) == 0.0f);
    /* the matching paper: 1e-3, then 5e-4 for epochs 2..10, then 2.5e-4 */
    CHECK(sf_lr_schedule_add(&ctx, &s, 1, 1e-3f) == SF_OK);
    CHECK(sf_lr_schedule_add(&ctx, &s, 2, 5e-4f) == SF_OK);
    CHECK(sf_lr_schedule_add(&ctx, &s, 11, 2.5e-4f) == SF_OK);
    CHECK(sf_lr_schedule_add(&ctx, &s, 11, 1e-4f) == SF_ERR_INVALID);
    CHECK(sf_lr_schedule_at(&s, 0) == 1e-3f && sf_lr_schedule_at(&s, 1) == 1e-3f);
    CHECK(sf_lr_schedule_at(&s, 2) == 5e-4f && sf_lr_schedule_at(&s, 10) == 5e-4f);
    CHECK(sf_lr_schedule_at(&s, 11) == 2.5e-4f && sf_lr_schedule_at(&s, 500) == 2.5e-4f);
}

static void moments(const sf_tensor *t, double *mean, double *var)
{
    double s = 0, s2 = 0;
    size_t i;
    for (i = 0; i < t->size; i++) { s += t->data[i]; s2 += (double)t->data[i] * t->data[i]; }
    *mean = s / (double)t->size;
    *var = s2 / (double)t->size - *mean * *mean;
}

static void test_initializers(void)
{
    int shape[5] = {64, 32, 5, 5, 5}, fi, fo;
    sf_tensor *w = sf_tensor_create(&ctx, 5, shape, 0), *w2 = sf_tensor_create(&ctx, 5, shape, 0);
    sf_rng rng;
    double mean, var, a;
    size_t i;
    int inside = 1;
    sf_tensor_fans(w, &fi, &fo);
    CHECK(fi == 32 * 125 && fo == 64 * 125);
    /* 512,000 samples: the sample variance has a relative standard error of sqrt(2/n) = 0.2%,
       so 2% is a 10-sigma bound and the mean bound 0.003 is > 10 sigma of sqrt(var/n) */
    sf_rng_seed(&rng, 1, 0);
    sf_init_normal(w, &rng, 0.0f, sqrtf(0.015f));          /* the flow paper's N(0, 0.015) */
    moments(w, &mean, &var);
    CHECK(fabs(mean) < 0.003 && fabs(var / 0.015 - 1) < 0.02);
    sf_init_he_normal(w, &rng);
    moments(w, &mean, &var);
    CHECK(fabs(var / (2.0 / fi) - 1) < 0.02);
    sf_init_xavier_normal(w, &rng);
    moments(w, &mean, &var);
    CHECK(fabs(var / (2.0 / (fi + fo)) - 1) < 0.02);
    sf_init_xavier_uniform(w, &rng);
    a = sqrt(6.0 / (fi + fo));
    for (i = 0; i < w->size; i++) inside &= fabs(w->data[i]) <= a;
    moments(w, &mean, &var);
    CHECK(inside && fabs(var / (a * a / 3) - 1) < 0.02);
    sf_init_he_uniform(w, &rng);
    a = sqrt(6.0 / fi);
    moments(w, &mean, &var);
    CHECK(fabs(var / (a * a / 3) - 1) < 0.02);
    /* determinism: the same seed gives the same tensor */
    sf_rng_seed(&rng, 77, 3);
    sf_init_normal(w, &rng, 0, 1);
    sf_rng_seed(&rng, 77, 3);
    sf_init_normal(w2, &rng, 0, 1);
    CHECK(memcmp(w->data, w2->data, w->size * 4) == 0);
    sf_tensor_destroy(w);
    sf_tensor_destroy(w2);
}

/* ------------------------------------------------------------------ safetensors */
static void test_reads_independent_writer(void)
{
    sf_safetensors st;
    float v[24];
    const sf_st_tensor *e;
    int i;
    CHECK(sf_safetensors_load_file(&ctx, "tests/fixtures/independent.safetensors", &st) == SF_OK);
    CHECK(st.n_tensors == 9);
    e = sf_safetensors_find(&st, "weight");
    CHECK(e && e->dtype == SF_DTYPE_F32 && e->ndim == 3 && e->shape[2] == 4);
    CHECK(e && sf_safetensors_read_f32(&ctx, e, v, 24) == SF_OK);
    for (i = 0; e && i < 24; i++) CHECK(v[i] == i * 0.25f - 3.0f);
    e = sf_safetensors_find(&st, "bias");
    CHECK(e && e->dtype == SF_DTYPE_F64 && sf_safetensors_read_f32(&ctx, e, v, 5) == SF_OK);
    for (i = 0; e && i < 5; i++) CHECK(v[i] == (float)(1.0 / (i + 1)));
    e = sf_safetensors_find(&st, "half");
    CHECK(e && e->dtype == SF_DTYPE_F16 && sf_safetensors_read_f32(&ctx, e, v, 4) == SF_OK);
    CHECK(v[0] == 0.5f && v[1] == -2.0f && v[2] == 65504.0f && v[3] == ldexpf(1.0f, -14));
    e = sf_safetensors_find(&st, "brain");
    CHECK(e && e->dtype == SF_DTYPE_BF16 && sf_safetensors_read_f32(&ctx, e, v, 3) == SF_OK);
    CHECK(v[0] == 1.0f && v[1] == -0.5f && v[2] == 3.0f);
    e = sf_safetensors_find(&st, "steps");
    CHECK(e && e->dtype == SF_DTYPE_I64 && sf_safetensors_read_f32(&ctx, e, v, 4) == SF_OK);
    CHECK(v[0] == 1 && v[1] == -2 && v[3] == 1099511627776.0f);
    e = sf_safetensors_find(&st, "mask");
    CHECK(e && e->dtype == SF_DTYPE_U8 && sf_safetensors_read_f32(&ctx, e, v, 3) == SF_OK && v[2] == 255);
    e = sf_safetensors_find(&st, "scalar");
    CHECK(e && e->ndim == 0 && e->numel == 1 && sf_safetensors_read_f32(&ctx, e, v, 1) == SF_OK && v[0] == 7.5f);
    e = sf_safetensors_find(&st, "empty");
    CHECK(e && e->numel == 0 && e->nbytes == 0);
    e = sf_safetensors_find(&st, "caf\xc3\xa9/\xce\xb8");     /* UTF-8 of the \u escapes */
    CHECK(e && sf_safetensors_read_f32(&ctx, e, v, 1) == SF_OK && v[0] == 42.0f);
    CHECK(sf_safetensors_meta(&st, "epoch") && strcmp(sf_safetensors_meta(&st, "epoch"), "12") == 0);
    CHECK(sf_safetensors_meta(&st, "note") &&
          strcmp(sf_safetensors_meta(&st, "note"), "quote \" backslash \\ tab \t snowman \xe2\x98\x83") == 0);
    CHECK(sf_safetensors_read_f32(&ctx, sf_safetensors_find(&st, "weight"), v, 23) == SF_ERR_SHAPE);
    sf_safetensors_free(&st);
}


/* Builds a file image from a header text and n data bytes (all 0). */
static sf_result parse_text(const char *header, size_t data_bytes, size_t declared_extra)
{
    size_t hl = strlen(header), total = 8 + hl + data_bytes, i;
    unsigned char *buf = (unsigned char *)calloc(total + 1, 1);
    sf_safetensors st;
    sf_result r;
    uint64_t declared = hl + declared_extra;
    for (i = 0; i < 8; i++) buf[i] = (unsigned char)(declared >> (8 * i));
    memcpy(buf + 8, header, hl);
    r = sf_safetensors_parse(&ctx, buf, total, &st);
    if (r == SF_OK) sf_safetensors_free(&st);
    free(buf);
    return r;
}

static void test_rejects_corrupt_files(void)
{
    struct { const char *header; size_t data; sf_result want; const char *msg; } cases[] = {
        {"{\"a\":{\"dtype\":\"F32\",\"shape\":[2],\"data_offsets\":[0,8]}}", 8, SF_OK, ""},
        {"{}", 0, SF_OK, ""},
        {"{\"a\":{\"dtype\":\"F32\",\"shape\":[2],\"data_offsets\":[0,8]}}", 7, SF_ERR_FORMAT, "outside"},
        {"{\"a\":{\"dtype\":\"F32\",\"shape\":[3],\"data_offsets\":[0,8]}}", 8, SF_ERR_FORMAT, "need 12"},
        {"{\"a\":{\"dtype\":\"F33\",\"shape\":[2],\"data_offsets\":[0,8]}}", 8, SF_ERR_UNSUPPORTED, "F33"},
        {"{\"a\":{\"dtype\":\"F32\",\"shape\":[2]}}", 8, SF_ERR_FORMAT, "data_offsets"},
        {"{\"a\":{\"dtype\":\"F32\",\"shape\":[1],\"data_offsets\":[0,4]},\"b\":{\"dtype\":\"F32\",\"shape\":[1],\"data_offsets\":[0,4]}}", 4, SF_ERR_FORMAT, "overlaps"},
        {"{\"a\":{\"dtype\":\"F32\",\"shape\":[1],\"data_offsets\":[4,8]}}", 8, SF_ERR_FORMAT, "hole"},
        {"{\"a\":{\"dtype\":\"F32\",\"shape\":[1],\"data_offsets\":[0,4]}}", 8, SF_ERR_FORMAT, "after the last"},
        {"{\"a\":{\"dtype\":\"F32\",\"shape\":[1],\"data_offsets\":[0,4]},\"a\":{\"dtype\":\"F32\",\"shape\":[1],\"data_offsets\":[4,8]}}", 8, SF_ERR_FORMAT, "twice"},
        {"{\"a\":{\"dtype\":\"F32\",\"shape\":[4294967296,4294967296,4294967296],\"data_offsets\":[0,4]}}", 4, SF_ERR_FORMAT, "too large"},
        {"{\"a\":{\"dtype\":\"F32\",\"shape\":[1,1,1,1,1,1,1,1,1],\"data_offsets\":[0,4]}}", 4, SF_ERR_FORMAT, "8 dimensions"},
        {"{\"a\":{\"dtype\":\"F32\",\"shape\":[1],\"data_offsets\":[0,99999999999999999999999]}}", 4, SF_ERR_FORMAT, "too large"},
        {"{\"a\":{\"dtype\":\"F32\",\"shape\":[-1],\"data_offsets\":[0,4]}}", 4, SF_ERR_FORMAT, "non-negative"},
        {"{\"a\":{\"dtype\":\"F32\",\"shape\":[1],\"data_offsets\":[0,4]}", 4, SF_ERR_FORMAT, "expected"},
        {"[\"a\"]", 0, SF_ERR_FORMAT, "expected '{'"},
        {"{\"a\":{\"dtype\":\"F32\",\"shape\":[1],\"data_offsets\":[0,4]}} x", 4, SF_ERR_FORMAT, "trailing"},
        {"{\"a\":{\"dtype\":\"F32\",\"shape\":[1],\"data_offsets\":[0,4],\"extra\":{\"x\":[1,{\"y\":null}],\"z\":true}}}", 4, SF_OK, ""},
        {"{\"__metadata__\":{\"k\":1}}", 0, SF_ERR_FORMAT, "strings"},
        {"{\"__metadata__\":{\"k\":\"\\ud800\"}}", 0, SF_ERR_FORMAT, "surrogate"},
        {"{\"a\\u0000\":{}}", 0, SF_ERR_FORMAT, "NUL"},
        {"{\"a\":{\"dtype\":\"F32\",\"shape\":[1],\"data_offsets\":[0,4],\"x\":[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]}}", 4, SF_ERR_FORMAT, "deep"},
        {"{\"a\":{\"dtype\":\"F32\",\"shape\":[1],\"data_offsets\":[0,4]}}", 4, SF_OK, ""},
    };
    int i, n = (int)(sizeof cases / sizeof cases[0]);
    unsigned char tiny[4] = {1, 2, 3, 4};
    sf_safetensors st;
    for (i = 0; i < n; i++) {
        sf_result r = parse_text(cases[i].header, cases[i].data, 0);
        if (r != cases[i].want || (r != SF_OK && !strstr(ctx.message, cases[i].msg))) {
            printf("  case %d: got %s '%s', want %s '%s'\n", i, sf_result_name(r), ctx.message,
                   sf_result_name(cases[i].want), cases[i].msg);
            CHECK(0);
        }
    }
    CHECK(sf_safetensors_parse(&ctx, tiny, 4, &st) == SF_ERR_FORMAT && strstr(ctx.message, "too short"));
    CHECK(parse_text("{}", 0, 5) == SF_ERR_FORMAT && strstr(ctx.message, "past the end"));
    CHECK(parse_text("{}", 0, (size_t)200000000) == SF_ERR_FORMAT && strstr(ctx.message, "100 MB"));
}

/* Every prefix of a valid file is rejected cleanly (and never read out of bounds: ASan). */
static void test_every_truncation_is_rejected(void)
{
    sft_buf m = {NULL, 0, 0, 0};
    float data[6] = {1, 2, 3, 4, 5, 6};
    int shape[2] = {2, 3};
    sf_st_write_item it[2];
    const char *meta[2] = {"k", "v"};
    size_t cut;
    int bad = 0;
    it[0].name = "x"; it[0].data = data; it[0].ndim = 2; it[0].shape = shape;
    it[1].name = "y"; it[1].data = data; it[1].ndim = 1; it[1].shape = shape;
    CHECK(sf_safetensors_write_to_func(&ctx, sft_buf_write, &m, it, 2, meta, 1) == SF_OK);
    for (cut = 0; cut < m.len; cut++) {
        sf_safetensors st;
        unsigned char *copy = (unsigned char *)malloc(cut + 1);
        memcpy(copy, m.p, cut);
        if (sf_safetensors_parse(&ctx, copy, cut, &st) == SF_OK) { bad = 1; sf_safetensors_free(&st); }
        free(copy);
    }
    CHECK(!bad);
    free(m.p);
}

static void test_write_parse_round_trip(void)
{
    sft_buf m = {NULL, 0, 0, 0};
    float a[6] = {1, -2, 3.5f, 1e-30f, -0.0f, 7}, b[1] = {9}, back[6];
    int sa[2] = {2, 3};
    sf_st_write_item it[3];
    const char *meta[4] = {"name", "with \"quotes\" and \n newline", "empty", ""};
    sf_safetensors st;
    it[0].name = "a/b.c"; it[0].data = a; it[0].ndim = 2; it[0].shape = sa;
    it[1].name = "scalar"; it[1].data = b; it[1].ndim = 0; it[1].shape = NULL;
    it[2].name = "t\tab"; it[2].data = a; it[2].ndim = 1; it[2].shape = sa + 1;
    CHECK(sf_safetensors_write_to_func(&ctx, sft_buf_write, &m, it, 3, meta, 2) == SF_OK);
    CHECK((m.p[0] | (m.p[1] << 8)) % 8 == 0);           /* data 8-byte aligned */
    CHECK(sf_safetensors_parse(&ctx, m.p, m.len, &st) == SF_OK);
    CHECK(st.n_tensors == 3 && st.n_meta == 2);
    CHECK(sf_safetensors_read_f32(&ctx, sf_safetensors_find(&st, "a/b.c"), back, 6) == SF_OK);
    CHECK(memcmp(back, a, sizeof a) == 0);
    CHECK(sf_safetensors_find(&st, "scalar")->ndim == 0);
    CHECK(sf_safetensors_find(&st, "t\tab") && sf_safetensors_find(&st, "t\tab")->shape[0] == 3);
    CHECK(strcmp(sf_safetensors_meta(&st, "name"), meta[1]) == 0 && strcmp(sf_safetensors_meta(&st, "empty"), "") == 0);
    sf_safetensors_free(&st);
    free(m.p);
    /* a failing sink gives SF_ERR_IO */
    m.p = NULL; m.len = m.cap = 0; m.fail_after = 20;
    CHECK(sf_safetensors_write_to_func(&ctx, sft_buf_write, &m, it, 3, meta, 2) == SF_ERR_IO);
    free(m.p);
}

/* ------------------------------------------------------------------ checkpoints */
static void make_model(sf_params *ps, sf_optimizer *opt, uint64_t seed)
{
    int s1[2] = {4, 3}, s2[1] = {4};
    sf_rng rng;
    sf_adam_options o;
    memset(ps, 0, sizeof *ps);
    sf_rng_seed(&rng, seed, 0);
    sf_init_xavier_uniform(sf_params_add(&ctx, ps, "layer.weight", 2, s1), &rng);
    sf_init_normal(sf_params_add(&ctx, ps, "layer.bias", 1, s2), &rng, 0, 0.1f);
    memset(&o, 0, sizeof o);
    o.lr = 0.01f;
    sf_optimizer_init_adam(&ctx, opt, ps, &o);
}

static void train_steps_clearing(sf_params *ps, sf_optimizer *opt, int from, int n, int clear)
{
    sf_tape t;
    int step, xs[2] = {5, 3}, ys[2] = {5, 4};
    sf_tape_init(&t, &ctx);
    for (step = from; step < from + n; step++) {
        float x[15], y[20];
        int i;
        for (i = 0; i < 15; i++) x[i] = sinf((float)(i + step));
        for (i = 0; i < 20; i++) y[i] = cosf((float)(i * step));
        sf_tape_reset(&t);
        if (clear) sf_params_clear_grad(ps);
        else sf_params_zero_grad(ps);
        sf_backward(&t, sf_mse(&t, sf_linear(&t, sf_tape_from(&t, 2, xs, x), ps->tensors[0], ps->tensors[1]),
                               sf_tape_from(&t, 2, ys, y)));
        sf_optimizer_step(opt);
    }
    sf_tape_release(&t);
}

static void train_steps(sf_params *ps, sf_optimizer *opt, int from, int n) { train_steps_clearing(ps, opt, from, n, 0); }

/* Clearing (set to none) trains exactly as zeroing: the weight gradient overwrites the reused
   buffer, the bias adds into a zeroed one; a parameter outside the graph keeps no gradient and
   the optimizer leaves it alone; zeroing after clearing gives zeros again. */
static void test_clear_grad(void)
{
    sf_params a, b;
    sf_optimizer oa, ob;
    sf_tensor *unused;
    float *wbuf;
    int i, s3 = 3;
    size_t q;
    make_model(&a, &oa, 5);
    make_model(&b, &ob, 5);
    sf_optimizer_release(&ob);
    unused = sf_params_add(&ctx, &b, "unused", 1, &s3);
    sf_init_constant(unused, 2.0f);
    {
        sf_adam_options o;
        memset(&o, 0, sizeof o);
        o.lr = 0.01f;
        sf_optimizer_init_adam(&ctx, &ob, &b, &o);
    }
    wbuf = b.tensors[0]->grad;
    train_steps_clearing(&a, &oa, 0, 10, 0);
    train_steps_clearing(&b, &ob, 0, 10, 1);
    for (i = 0; i < a.count; i++) {
        CHECK(memcmp(a.tensors[i]->data, b.tensors[i]->data, a.tensors[i]->size * 4) == 0);
        CHECK(memcmp(a.tensors[i]->grad, b.tensors[i]->grad, a.tensors[i]->size * 4) == 0);
    }
    CHECK(b.tensors[0]->grad == wbuf);                         /* the same buffer, taken back */
    CHECK(unused->grad == NULL && unused->data[0] == 2.0f && unused->data[2] == 2.0f);
    sf_params_clear_grad(&b);
    CHECK(b.tensors[0]->grad == NULL && b.tensors[1]->grad == NULL);
    CHECK(sf_clip_grad_norm(&b, 1.0f) == 0.0f);
    sf_params_zero_grad(&b);
    for (i = 0; i < b.count; i++)
        for (q = 0; q < b.tensors[i]->size; q++) CHECK(b.tensors[i]->grad && b.tensors[i]->grad[q] == 0.0f);
    sf_params_clear_grad(&b);   /* freed with the parameters while set aside: no leak */
    sf_optimizer_release(&oa); sf_optimizer_release(&ob);
    sf_params_free(&a); sf_params_free(&b);
}

static int file_exists(const char *path)
{
    FILE *f = fopen(path, "rb");
    if (f) fclose(f);
    return f != NULL;
}

static void test_checkpoint_resume_is_exact(void)
{
    sf_params a, b;
    sf_optimizer oa, ob;
    const char *path = "build/test_resume.safetensors", *meta[2] = {"epoch", "3"};
    sf_safetensors st;
    int i;
    make_model(&a, &oa, 1);
    make_model(&b, &ob, 2); /* other values, overwritten by the load */
    train_steps(&a, &oa, 0, 10);
    CHECK(sf_checkpoint_save(&ctx, path, &a, &oa, meta, 1) == SF_OK);
    CHECK(!file_exists("build/test_resume.safetensors.sf-partial-0"));
    CHECK(sf_checkpoint_load(&ctx, path, &b, &ob) == SF_OK);
    CHECK(ob.step == 10);
    train_steps(&a, &oa, 10, 10);
    train_steps(&b, &ob, 10, 10);
    for (i = 0; i < a.count; i++) CHECK(memcmp(a.tensors[i]->data, b.tensors[i]->data, a.tensors[i]->size * 4) == 0);
    CHECK(sf_safetensors_load_file(&ctx, path, &st) == SF_OK);
    CHECK(st.n_tensors == 6 && sf_safetensors_find(&st, "adam.v.layer.bias"));
    CHECK(strcmp(sf_safetensors_meta(&st, "epoch"), "3") == 0 && strcmp(sf_safetensors_meta(&st, "optim.kind"), "adam") == 0);
    sf_safetensors_free(&st);
    sf_optimizer_release(&oa); sf_optimizer_release(&ob);
    sf_params_free(&a); sf_params_free(&b);
}

static void test_checkpoint_load_errors_change_nothing(void)
{
    sf_params a, c;
    sf_optimizer oa, oc;
    sf_sgd_options so;
    int s1[2] = {4, 4};
    float before;
    const char *path = "build/test_ckpt_err.safetensors";
    make_model(&a, &oa, 1);
    CHECK(sf_checkpoint_save(&ctx, path, &a, NULL, NULL, 0) == SF_OK);
    /* params only: loading optimizer state from it fails */
    CHECK(sf_checkpoint_load(&ctx, path, &a, &oa) == SF_ERR_FORMAT && strstr(ctx.message, "optimizer"));
    memset(&c, 0, sizeof c);
    sf_params_add(&ctx, &c, "layer.bias", 1, s1 + 1);
    sf_params_add(&ctx, &c, "layer.weight", 2, s1);      /* (4, 4) where the file has (4, 3) */
    c.tensors[0]->data[0] = before = 123.0f;
    CHECK(sf_checkpoint_load(&ctx, path, &c, NULL) == SF_ERR_SHAPE && strstr(ctx.message, "layer.weight"));
    CHECK(c.tensors[0]->data[0] == before);              /* validated before anything was copied */
    sf_params_free(&c);
    memset(&c, 0, sizeof c);
    sf_params_add(&ctx, &c, "missing", 1, s1);
    CHECK(sf_checkpoint_load(&ctx, path, &c, NULL) == SF_ERR_FORMAT && strstr(ctx.message, "'missing' is missing"));
    sf_params_free(&c);
    memset(&so, 0, sizeof so);
    CHECK(sf_optimizer_init_sgd(&ctx, &oc, &a, &so) == SF_OK);
    CHECK(sf_checkpoint_save(&ctx, path, &a, &oa, NULL, 0) == SF_OK);
    CHECK(sf_checkpoint_load(&ctx, path, &a, &oc) == SF_ERR_FORMAT && strstr(ctx.message, "sgd"));
    CHECK(sf_checkpoint_load(&ctx, "build/does/not/exist.safetensors", &a, NULL) == SF_ERR_IO);
    sf_optimizer_release(&oc);
    sf_optimizer_release(&oa);
    sf_params_free(&a);
}

static sf_result produce_then_fail(sf_context *c, sf_write_fn fn, void *fn_user, void *user)
{
    (void)user;
    fn(fn_user, "partial", 7);
    return sf_error(c, SF_ERR_IO, "simulated failure in the middle of a write");
}

static void test_atomic_write_keeps_old_file(void)
{
    sf_params a;
    sf_optimizer oa;
    const char *path = "build/test_atomic.safetensors";
    unsigned char *before, *after;
    size_t nb, na;
    make_model(&a, &oa, 5);
    CHECK(sf_checkpoint_save(&ctx, path, &a, &oa, NULL, 0) == SF_OK);
    CHECK(sf_read_file(&ctx, path, &before, &nb) == SF_OK);
    CHECK(sf_write_file_atomic(&ctx, path, produce_then_fail, NULL) == SF_ERR_IO);
    CHECK(sf_read_file(&ctx, path, &after, &na) == SF_OK);
    CHECK(na == nb && memcmp(before, after, nb) == 0);
    CHECK(!file_exists("build/test_atomic.safetensors.sf-partial-0"));
    CHECK(sf_checkpoint_save(&ctx, "build/no/such/dir/x.safetensors", &a, NULL, NULL, 0) == SF_ERR_IO);
    free(before);
    free(after);
    sf_optimizer_release(&oa);
    sf_params_free(&a);
}

#ifdef HAVE_FORK
/* A writer killed in the middle of a write leaves the old file as it was. */
static sf_result produce_slowly(sf_context *c, sf_write_fn fn, void *fn_user, void *user)
{
    static char chunk[65536];
    struct timespec ts;
    int i;
    (void)c; (void)user;
    memset(chunk, 'x', sizeof chunk);
    ts.tv_sec = 0;
    ts.tv_nsec = 2000000;
    for (i = 0; i < 500; i++) {          /* 32 MB over about a second */
        fn(fn_user, chunk, sizeof chunk);
        nanosleep(&ts, NULL);
    }
    return SF_OK;
}

static void test_killed_writer_keeps_old_file(void)
{
    sf_params a;
    sf_optimizer oa;
    const char *path = "build/test_killed.safetensors";
    unsigned char *before, *after;
    size_t nb, na;
    pid_t child;
    int status, waited = 0;
    make_model(&a, &oa, 7);
    remove("build/test_killed.safetensors.sf-partial-0");
    CHECK(sf_checkpoint_save(&ctx, path, &a, &oa, NULL, 0) == SF_OK);
    CHECK(sf_read_file(&ctx, path, &before, &nb) == SF_OK);
    fflush(stdout);
    child = fork();
    if (child == 0) {
        sf_context c;
        memset(&c, 0, sizeof c);
        sf_write_file_atomic(&c, path, produce_slowly, NULL);
        _exit(0);
    }
    CHECK(child > 0);
    /* kill it once the temporary file exists and has grown (the write is under way) */
    while (waited < 2000) {
        FILE *f = fopen("build/test_killed.safetensors.sf-partial-0", "rb");
        long size = 0;
        struct timespec ts;
        if (f) { fseek(f, 0, SEEK_END); size = ftell(f); fclose(f); }
        if (size > 1000000) break;
        ts.tv_sec = 0; ts.tv_nsec = 1000000;
        nanosleep(&ts, NULL);
        waited++;
    }
    CHECK(waited < 2000);
    kill(child, SIGKILL);
    waitpid(child, &status, 0);
    CHECK(WIFSIGNALED(status));
    CHECK(sf_read_file(&ctx, path, &after, &na) == SF_OK);
    CHECK(na == nb && memcmp(before, after, nb) == 0);
    /* the checkpoint still loads; the killed writer's partial file is left beside it */
    CHECK(sf_checkpoint_load(&ctx, path, &a, &oa) == SF_OK);
    remove("build/test_killed.safetensors.sf-partial-0");
    free(before);
    free(after);
    sf_optimizer_release(&oa);
    sf_params_free(&a);
}
#endif

int main(void)
{
    RUN(test_optimizers_vs_torch);
    RUN(test_clip_grad_norm_vs_torch);
    RUN(test_lr_schedule);
    RUN(test_initializers);
    RUN(test_reads_independent_writer);
    RUN(test_rejects_corrupt_files);
    RUN(test_every_truncation_is_rejected);
    RUN(test_write_parse_round_trip);
    RUN(test_clear_grad);
    RUN(test_checkpoint_resume_is_exact);
    RUN(test_checkpoint_load_errors_change_nothing);
    RUN(test_atomic_write_keeps_old_file);
#ifdef HAVE_FORK
    RUN(test_killed_writer_keeps_old_file);
#endif
    sf_context_release(&ctx);
    TEST_MAIN_END();
}
