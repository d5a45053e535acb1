/* FeaStConv and patch pooling: PyTorch references (PyG semantics) on a random graph with
   isolated vertices and on the bunny's edge graph, finite differences, thread determinism,
   pooling against brute force. */
#define SF_THREADS
#define SHAPEFLOW_IMPLEMENTATION
#include "../shapeflow.h"
#include <math.h>
#include <stdio.h>
#include <string.h>
#include <float.h>
#include "sf_test.h"
#include "mesh_shapes.h"
#include <stdlib.h>

static sf_context ctx;
static sf_safetensors fx;

static sf_tensor *fixture(const char *prefix, const char *name, int rg) { return sft_fixture(&ctx, &fx, prefix, name, rg); }

static int fixture_graph(const char *prefix, sf_graph *g)
{
    sf_tensor *off = fixture(prefix, "offsets", 0), *adj = fixture(prefix, "adj", 0);
    size_t i;
    if (!off || !adj) return 0;
    g->n_nodes = (int)off->size - 1;
    g->offsets = (int32_t *)malloc(sizeof(int32_t) * off->size);
    g->adj = (int32_t *)malloc(sizeof(int32_t) * (adj->size + 1));
    g->weights = NULL;
    for (i = 0; i < off->size; i++) g->offsets[i] = (int32_t)off->data[i];
    for (i = 0; i < adj->size; i++) g->adj[i] = (int32_t)adj->data[i];
    sf_tensor_destroy(off);
    sf_tensor_destroy(adj);
    return 1;
}

/* Both sides compute in float32 and sum up to ~2000 terms (dW over all nodes) in other orders:
   relative differences stay below 2000 * 6e-8 ~ 1e-4, so |a - b| <= 2e-4 (1 + |b|) holds with
   room, while a wrong formula is off by O(1). */
static int close_tol(const char *what, const float *a, const float *b, size_t n, double tol)
{
    size_t i;
    for (i = 0; i < n; i++)
        if (!(fabs(a[i] - b[i]) <= tol * (1 + fabs(b[i])))) {
            printf("  %s[%lu] = %.7g, PyTorch %.7g\n", what, (unsigned long)i, a[i], b[i]);
            return 0;
        }
    return 1;
}
static int close_all(const char *what, const float *a, const float *b, size_t n) { return close_tol(what, a, b, n, 2e-4); }

/* Runs the layer forward and backward on a fixture's graph and inputs; res[0] = y, res[1..5] =
   the gradients of x, w, u, c, b (malloc'd copies), n[k] their sizes. */
static int feast_run(const char *prefix, sf_context *c, float **res, size_t *n)
{
    sf_graph g;
    sf_tensor *ins[5], *dy, *y;
    const char *names[5] = {"x", "w", "u", "c", "b"};
    sf_tape t;
    int k, ok = 1;
    if (!fixture_graph(prefix, &g)) return 0;
    for (k = 0; k < 5; k++) ins[k] = fixture(prefix, names[k], 1);
    dy = fixture(prefix, "dy", 0);
    sf_tape_init(&t, c);
    y = sf_feastconv(&t, ins[0], &g, ins[1], ins[2], ins[3], ins[4]);
    if (!y || sf_backward_from(&t, y, dy->data) != SF_OK) { printf("  %s: %s\n", prefix, c->message); ok = 0; }
    for (k = 0; k < 6; k++) {
        const sf_tensor *src = k == 0 ? y : ins[k - 1];
        const float *v = k == 0 ? (y ? y->data : NULL) : src->grad;
        n[k] = src ? src->size : 0;
        res[k] = (float *)malloc(sizeof(float) * (n[k] + 1));
        if (ok && v) memcpy(res[k], v, sizeof(float) * n[k]);
    }
    sf_tape_release(&t);
    for (k = 0; k < 5; k++) sf_tensor_destroy(ins[k]);
    sf_tensor_destroy(dy);
    free(g.offsets); free(g.adj);
    return ok;
}

static int compare_with_torch(const char *prefix, sf_context *c)
{
    const char *names[6] = {"y", "dx", "dw", "du", "dc", "db"};
    float *res[6];
    size_t n[6];
    int k, ok = feast_run(prefix, c, res, n);
    for (k = 0; k < 6; k++) {
        sf_tensor *ref = fixture(prefix, names[k], 0);
        ok = ok && ref && ref->size == n[k] && close_all(names[k], res[k], ref->data, n[k]);
        sf_tensor_destroy(ref);
        free(res[k]);
    }
    return ok;
}

static void test_feastconv_vs_torch_random_graph(void)
{
    CHECK(compare_with_torch("random", &ctx));
    CHECK(compare_with_torch("random9", &ctx));
    CHECK(compare_with_torch("wide", &ctx));      /* > 16 input channels */
    CHECK(compare_with_torch("heads20", &ctx));   /* > 16 heads */
}
static void test_feastconv_vs_torch_bunny(void)
{
    CHECK(compare_with_torch("bunny", &ctx));
    CHECK(compare_with_torch("bunnywide", &ctx));   /* 20 channels: the wide kernels, 3 blocks of ds */
}

/* Six disjoint copies of a fixture's graph (the bunny's: 11,034 nodes) with its inputs
   repeated. At 6 channels (bunny) the backward's blocks hold 2,688 nodes, so blocks end inside
   copies and the per-block source pass meets sources whose slots span two blocks; all of s
   (0.6M values) is kept by the forward. At 20 channels (bunnywide) s is 2M values, so the
   backward forms it again for dW in chunks of 448 nodes, which end inside copies too. Each
   copy's y and dx must be PyTorch's; the parameter gradients six times PyTorch's (sums over
   11k nodes in float32: 6.6e-4 relative, so 1e-3 (1 + |b|)). The outputs (y, dx, dw, du, dc,
   db) are returned in got (malloc'd). */
static int feast_copies(const char *prefix, sf_context *cx, float *got[6], size_t sizes[6])
{
    const char *names[5] = {"x", "w", "u", "c", "b"}, *refs[6] = {"y", "dx", "dw", "du", "dc", "db"};
    sf_graph g, g6;
    sf_tensor *ins[5], *dy, *x6, *y, *ref;
    sf_tape t;
    int n, nn, copies = 6, c, k, ok = 1, shape[2];
    size_t i, ne, row;
    float *dy6;
    for (k = 0; k < 6; k++) { got[k] = NULL; sizes[k] = 0; }
    if (!fixture_graph(prefix, &g)) return 0;
    n = g.n_nodes; ne = (size_t)g.offsets[n]; nn = copies * n;
    g6.n_nodes = nn; g6.weights = NULL;
    g6.offsets = (int32_t *)malloc(sizeof(int32_t) * ((size_t)nn + 1));
    g6.adj = (int32_t *)malloc(sizeof(int32_t) * ne * copies);
    for (c = 0; c < copies; c++) {
        for (k = 0; k < n; k++) g6.offsets[c * n + k] = (int32_t)(c * ne) + g.offsets[k];
        for (i = 0; i < ne; i++) g6.adj[c * ne + i] = c * n + g.adj[i];
    }
    g6.offsets[nn] = (int32_t)(copies * ne);
    for (k = 0; k < 5; k++) ins[k] = fixture(prefix, names[k], 1);
    dy = fixture(prefix, "dy", 0);
    row = ins[0]->size / (size_t)n;
    shape[0] = nn; shape[1] = (int)row;
    x6 = sf_tensor_create(cx, 2, shape, 1);
    dy6 = (float *)malloc(sizeof(float) * dy->size * copies);
    for (c = 0; c < copies; c++) {
        memcpy(x6->data + (size_t)c * ins[0]->size, ins[0]->data, sizeof(float) * ins[0]->size);
        memcpy(dy6 + (size_t)c * dy->size, dy->data, sizeof(float) * dy->size);
    }
    sf_tape_init(&t, cx);
    y = sf_feastconv(&t, x6, &g6, ins[1], ins[2], ins[3], ins[4]);
    if (!y || sf_backward_from(&t, y, dy6) != SF_OK) { printf("  %s copies: %s\n", prefix, cx->message); ok = 0; y = NULL; }
    for (k = 0; k < 6 && y; k++) {
        const float *out = k == 0 ? y->data : k == 1 ? x6->grad : ins[k - 1]->grad;
        sizes[k] = k == 0 ? y->size : k == 1 ? x6->size : ins[k - 1]->size;
        got[k] = (float *)malloc(sizeof(float) * sizes[k]);
        memcpy(got[k], out, sizeof(float) * sizes[k]);
        ref = fixture(prefix, refs[k], 0);
        if (k < 2) {
            for (c = 0; c < copies; c++) ok &= close_all(refs[k], out + (size_t)c * ref->size, ref->data, ref->size);
        } else {
            for (i = 0; i < ref->size; i++) ref->data[i] *= (float)copies;
            ok &= close_tol(refs[k], out, ref->data, ref->size, 1e-3);
        }
        sf_tensor_destroy(ref);
    }
    sf_tape_release(&t);
    for (k = 0; k < 5; k++) sf_tensor_destroy(ins[k]);
    sf_tensor_destroy(dy); sf_tensor_destroy(x6); free(dy6);
    free(g.offsets); free(g.adj); free(g6.offsets); free(g6.adj);
    return ok;
}

/* Both fixtures as copies; bunnywide also at 2 threads, to the bit the one-thread results
   (s formed again in chunks, with the chunks' tasks shared out) */
static void test_feastconv_vs_torch_copies(void)
{
    sf_context c2 = {SF_OK, {0}, NULL, NULL, NULL, 0, NULL, NULL, 0, 0};
    sf_thread_pool *pool = sf_thread_pool_create(2);
    float *got[6], *got2[6];
    size_t sz[6], sz2[6];
    int k, ok;
    ok = feast_copies("bunny", &ctx, got, sz);
    for (k = 0; k < 6; k++) free(got[k]);
    ok &= feast_copies("bunnywide", &ctx, got, sz);
    sf_context_set_thread_pool(&c2, pool);
    ok &= feast_copies("bunnywide", &c2, got2, sz2);
    for (k = 0; k < 6; k++) {
        if (!got[k] || !got2[k] || sz[k] != sz2[k] || memcmp(got[k], got2[k], sizeof(float) * sz[k]) != 0) {
            printf("  bunnywide copies, 2 threads: output %d differs from one thread's\n", k);
            ok = 0;
        }
        free(got[k]); free(got2[k]);
    }
    CHECK(ok);
    sf_thread_pool_destroy(pool);
    sf_context_release(&c2);
}

/* The bias is added as the product writes y (W2 packed once), or after it (M * in beyond one
   block of the product): with it, y must be y without it plus b, to the bit (one rounding
   either way), over 40 output columns (a full 32-column panel and a part). */
static void check_bias_columns(int c_in, int heads)
{
    sf_graph g;
    sf_tape t;
    sf_rng rng;
    sf_tensor *x, *w, *u, *c, *b, *y0, *y1;
    int n, k, ok = 1, sx[2], sw[2], su[2], sc[1], sb[1] = {40};
    size_t i;
    CHECK(fixture_graph("bunny", &g));
    n = g.n_nodes; sx[0] = n; sx[1] = c_in;
    sw[0] = heads * 40; sw[1] = c_in; su[0] = heads; su[1] = c_in; sc[0] = heads;
    sf_rng_seed(&rng, 7, 0);
    x = sf_tensor_create(&ctx, 2, sx, 0); w = sf_tensor_create(&ctx, 2, sw, 0); u = sf_tensor_create(&ctx, 2, su, 0);
    c = sf_tensor_create(&ctx, 1, sc, 0); b = sf_tensor_create(&ctx, 1, sb, 0);
    sf_init_normal(x, &rng, 0, 1); sf_init_normal(w, &rng, 0, 0.2f); sf_init_normal(u, &rng, 0, 0.2f);
    sf_init_normal(c, &rng, 0, 0.2f); sf_init_normal(b, &rng, 0, 1);
    sf_tape_init(&t, &ctx);
    y0 = sf_feastconv(&t, x, &g, w, u, c, NULL);
    y1 = sf_feastconv(&t, x, &g, w, u, c, b);
    CHECK(y0 && y1);
    for (i = 0; y0 && y1 && i < y1->size; i++) {
        k = (int)(i % 40);
        if (y1->data[i] != y0->data[i] + b->data[k]) { printf("  y[%lu]: %.9g, without bias %.9g + %.9g\n", (unsigned long)i, y1->data[i], y0->data[i], b->data[k]); ok = 0; break; }
    }
    CHECK(ok);
    sf_tape_release(&t);
    sf_tensor_destroy(x); sf_tensor_destroy(w); sf_tensor_destroy(u); sf_tensor_destroy(c); sf_tensor_destroy(b);
    free(g.offsets); free(g.adj);
}
static void test_feastconv_bias_columns(void)
{
    check_bias_columns(24, 3);    /* M * in = 72: packed once */
    check_bias_columns(150, 9);   /* 1350, deeper than one block: sf_sgemm, then the bias */
}

/* After sf_params_clear_grad the next backward gets the old gradient buffers back as fresh
   ones, still holding the old values: every gradient must be written, not added to (dx is
   zeroed row by row inside the layer). Two passes, the second against PyTorch. */
static void test_feastconv_cleared_grads(void)
{
    const char *names[5] = {"x", "w", "u", "c", "b"}, *refs[5] = {"dx", "dw", "du", "dc", "db"};
    sf_graph g;
    sf_params ps;
    sf_tensor *p[5], *dy, *y;
    sf_tape t;
    int k, pass, ok = 1;
    CHECK(fixture_graph("bunnywide", &g));
    memset(&ps, 0, sizeof ps);
    for (k = 0; k < 5; k++) {
        sf_tensor *f = fixture("bunnywide", names[k], 0);
        p[k] = sf_params_add(&ctx, &ps, names[k], f->ndim, f->shape);
        memcpy(p[k]->data, f->data, sizeof(float) * f->size);
        sf_tensor_destroy(f);
    }
    dy = fixture("bunnywide", "dy", 0);
    sf_tape_init(&t, &ctx);
    for (pass = 0; pass < 2; pass++) {
        sf_tape_reset(&t);
        sf_params_clear_grad(&ps);
        y = sf_feastconv(&t, p[0], &g, p[1], p[2], p[3], p[4]);
        CHECK(y && sf_backward_from(&t, y, dy->data) == SF_OK);
    }
    for (k = 0; k < 5; k++) {
        sf_tensor *ref = fixture("bunnywide", refs[k], 0);
        ok &= ref && p[k]->grad && close_all(refs[k], p[k]->grad, ref->data, ref->size);
        sf_tensor_destroy(ref);
    }
    CHECK(ok);
    sf_tape_release(&t);
    sf_params_free(&ps);
    sf_tensor_destroy(dy);
    free(g.offsets); free(g.adj);
}

static void test_feastconv_vs_torch_two_threads(void)
{
    sf_context c = {SF_OK, {0}, NULL, NULL, NULL, 0, NULL, NULL, 0, 0};
    sf_thread_pool *pool = sf_thread_pool_create(2);
    sf_context_set_thread_pool(&c, pool);
    CHECK(compare_with_torch("bunny", &c));
    CHECK(compare_with_torch("bunnywide", &c));
    sf_thread_pool_destroy(pool);
    sf_context_release(&c);
}

/* 1, 2 and 3 threads give the same bits: the tasks are cut by the problem size only. With
   threads the backward takes blocks of twice the nodes (bunnywide: 3 blocks alone, 2 with
   threads), so this also checks that its sums do not depend on the blocks; and alone, at 20
   channels, pass A does pass B's work, which must add in pass B's order. */
static void test_feastconv_threads_same_bits(void)
{
    const char *prefixes[2] = {"bunny", "bunnywide"};
    int p, th, k, ok = 1;
    for (p = 0; p < 2; p++) {
        float *ref[6];
        size_t n[6];
        ok &= feast_run(prefixes[p], &ctx, ref, n);
        for (th = 2; th <= 3; th++) {
            sf_context c = {SF_OK, {0}, NULL, NULL, NULL, 0, NULL, NULL, 0, 0};
            sf_thread_pool *pool = sf_thread_pool_create(th);
            float *got[6];
            size_t m[6];
            sf_context_set_thread_pool(&c, pool);
            ok &= feast_run(prefixes[p], &c, got, m);
            for (k = 0; k < 6; k++) {
                if (m[k] != n[k] || memcmp(got[k], ref[k], sizeof(float) * n[k]) != 0) {
                    printf("  %s, %d threads: output %d differs\n", prefixes[p], th, k);
                    ok = 0;
                }
                free(got[k]);
            }
            sf_thread_pool_destroy(pool);
            sf_context_release(&c);
        }
        for (k = 0; k < 6; k++) free(ref[k]);
    }
    CHECK(ok);
}

/* Without a backward the forward forms s block by block (1,344 nodes a block at 6 channels, 392
   at 20: the bunny's 1,839 nodes in 2 and 5 blocks, the last ones short); with one, all of s at
   once (it is small enough to be kept for the backward). Every row's sums run in the same order either way, so y must be the same bits. */
static void test_feastconv_inference_same_bits(void)
{
    const char *prefixes[2] = {"bunny", "bunnywide"}, *names[5] = {"x", "w", "u", "c", "b"};
    int p, k, ok = 1;
    for (p = 0; p < 2; p++) {
        float *ref[6];
        size_t n[6];
        sf_graph g;
        sf_tensor *ins[5], *y;
        sf_tape t;
        ok &= feast_run(prefixes[p], &ctx, ref, n);
        if (!fixture_graph(prefixes[p], &g)) { ok = 0; continue; }
        for (k = 0; k < 5; k++) ins[k] = fixture(prefixes[p], names[k], 1);
        sf_tape_init(&t, &ctx);
        t.no_grad = 1;
        y = sf_feastconv(&t, ins[0], &g, ins[1], ins[2], ins[3], ins[4]);
        if (!y || y->size != n[0] || memcmp(y->data, ref[0], sizeof(float) * n[0]) != 0) {
            printf("  %s: the inference forward differs from the training forward\n", prefixes[p]);
            ok = 0;
        }
        sf_tape_release(&t);
        for (k = 0; k < 5; k++) sf_tensor_destroy(ins[k]);
        for (k = 0; k < 6; k++) free(ref[k]);
        free(g.offsets); free(g.adj);
    }
    CHECK(ok);
}

/* finite differences on a small graph with an isolated node and a self-loop in the CSR */
static sf_graph small_graph;
static sf_tensor *build_feast(sf_tape *t, sf_tensor **in, void *user)
{
    (void)user;
    return sf_feastconv(t, in[0], &small_graph, in[1], in[2], in[3], in[4]);
}

static void check_feastconv_gradients(int c_in, int heads, int c_out)
{
    /* 6 nodes: 0-1-2-3 path, 3-4, node 5 isolated, and a self-loop 2-2 that must be ignored */
    int32_t off[7] = {0, 1, 3, 6, 8, 9, 9}, adj[9] = {1, 0, 2, 1, 2, 3, 2, 4, 3};
    int sx[2], sw[2], su[2], sc[1], sb[1];
    sf_tensor *in[5];
    sf_rng rng;
    sf_gradcheck_report rep;
    sf_gradcheck_options o;
    int i;
    sx[0] = 6; sx[1] = c_in; sw[0] = heads * c_out; sw[1] = c_in; su[0] = heads; su[1] = c_in; sc[0] = heads; sb[0] = c_out;
    small_graph.n_nodes = 6; small_graph.offsets = off; small_graph.adj = adj; small_graph.weights = NULL;
    sf_rng_seed(&rng, 4, 4);
    in[0] = sf_tensor_create(&ctx, 2, sx, 1); in[1] = sf_tensor_create(&ctx, 2, sw, 1);
    in[2] = sf_tensor_create(&ctx, 2, su, 1); in[3] = sf_tensor_create(&ctx, 1, sc, 1); in[4] = sf_tensor_create(&ctx, 1, sb, 1);
    for (i = 0; i < 5; i++) sf_init_uniform(in[i], &rng, -1, 1);
    /* logits u . (x_j - x_i) of O(1) at any width: the softmax stays smooth at the step size */
    for (i = 0; i < (int)in[2]->size; i++) in[2]->data[i] *= 2.0f / sqrtf((float)c_in);
    /* and outputs of O(1): with W in [-1, 1] a sum over 128 channels grows to ~10, and the
       float32 rounding of the loss, over a step of 1e-3, then reaches the tolerance */
    for (i = 0; i < (int)in[1]->size; i++) in[1]->data[i] /= sqrtf((float)c_in);
    memset(&o, 0, sizeof o);
    o.max_per_input = 100;
    /* tolerances as in test_tensor.c: smooth function, O(1) values */
    CHECK(sf_gradcheck(&ctx, build_feast, NULL, in, 5, &o, &rep) == SF_OK);
    if (rep.failed) printf("  %d of %d failed: input %d [%lu] analytic %g numeric %g\n", rep.failed, rep.checked, rep.worst_input,
                           (unsigned long)rep.worst_index, rep.worst_analytic, rep.worst_numeric);
    CHECK(rep.failed == 0 && rep.checked > 100);
    for (i = 0; i < 5; i++) sf_tensor_destroy(in[i]);
}

/* the small-input kernels (4 channels, 3 heads) and the wide ones (70 channels, 9 heads: the
   64-column block, a 6-column tail, and a last group of one head); then widths that fill the
   backward's column blocks exactly (32: two vectors, 128: eight, unmasked) and 48 (four
   vectors, the last masked off); then head counts the dq passes split unevenly */
static void test_feastconv_gradients(void)
{
    check_feastconv_gradients(4, 3, 5);
    check_feastconv_gradients(70, 9, 3);
    check_feastconv_gradients(32, 9, 3);
    check_feastconv_gradients(48, 4, 2);
    check_feastconv_gradients(128, 9, 2);
    check_feastconv_gradients(40, 11, 2);   /* dq passes of 4 + 4 + 3 heads (one row repeated) */
    check_feastconv_gradients(17, 2, 3);    /* one pass of 2 heads, a 1-column tail */
}

static void test_feastconv_rejects_bad_shapes(void)
{
    sf_graph g;
    int32_t off[3] = {0, 1, 2}, adj[2] = {1, 0};
    int sx[2] = {3, 4}, sw[2] = {10, 4}, su[2] = {3, 4}, sc[1] = {3};
    sf_tape t;
    sf_tensor *x, *w, *u, *c;
    g.n_nodes = 2; g.offsets = off; g.adj = adj; g.weights = NULL;
    sf_tape_init(&t, &ctx);
    x = sf_tape_zeros(&t, 2, sx); w = sf_tape_zeros(&t, 2, sw); u = sf_tape_zeros(&t, 2, su); c = sf_tape_zeros(&t, 1, sc);
    CHECK(sf_feastconv(&t, x, &g, w, u, c, NULL) == NULL && t.error == SF_ERR_SHAPE);   /* 10 % 3 != 0 */
    sf_tape_reset(&t);
    sw[0] = 9;
    x = sf_tape_zeros(&t, 2, sx); w = sf_tape_zeros(&t, 2, sw); u = sf_tape_zeros(&t, 2, su); c = sf_tape_zeros(&t, 1, sc);
    CHECK(sf_feastconv(&t, x, &g, w, u, c, NULL) == NULL && strstr(ctx.message, "the graph has 2 nodes, x has 3 rows"));
    sf_tape_release(&t);
}

/* ---------------------------------------------------------------------- pooling */
static sf_patch_hierarchy hier;

static void make_hierarchy(void)
{
    sf_mesh m;
    sf_graph g;
    sf_patch_options o;
    const float c0[3] = {0, 0, 0};
    make_sphere(&ctx, &m, 10, 12, 1.0f, c0);
    sf_mesh_graph(&ctx, &m, &g);
    memset(&o, 0, sizeof o);
    o.n_levels = 2; o.counts[0] = 30; o.counts[1] = 8; o.skip_center_distances = 1;
    sf_patch_hierarchy_build(&ctx, &g, &o, &hier);
    sf_graph_free(&g);
    sf_mesh_free(&m);
}

static void test_pooling_against_brute_force(void)
{
    sf_tape t;
    sf_rng rng;
    int l, bad = 0, n0 = hier.n_vertices, C = 3, s[2];
    sf_tape_init(&t, &ctx);
    sf_rng_seed(&rng, 2, 2);
    for (l = 0; l < hier.n_levels; l++) {
        int n = hier.levels[l].n_patches, p, v, ch;
        sf_tensor *xv, *pooled, *back;
        s[0] = n0; s[1] = C;
        xv = sf_tape_tensor(&t, 2, s);
        sf_init_normal(xv, &rng, 0, 1);
        pooled = sf_pool_vertices(&t, xv, &hier, l);
        back = sf_unpool_vertices(&t, pooled, &hier, l);
        for (p = 0; pooled && p < n; p++)
            for (ch = 0; ch < C; ch++) {
                float mx = -FLT_MAX;
                for (v = 0; v < n0; v++) if (hier.levels[l].patch_of_vertex[v] == p && xv->data[v * C + ch] > mx) mx = xv->data[v * C + ch];
                bad |= pooled->data[p * C + ch] != mx;
            }
        for (v = 0; back && v < n0; v++) bad |= back->data[v * C] != pooled->data[hier.levels[l].patch_of_vertex[v] * C];
        if (l >= 1) {
            /* level l-1 -> l: max over the fine patches overlapping each coarse patch, which is
               the same as unpooling to the vertices and taking the max over the coarse patch */
            int nf = hier.levels[l - 1].n_patches;
            sf_tensor *xf, *pc, *ref, *uf, *ref2;
            s[0] = nf;
            xf = sf_tape_tensor(&t, 2, s);
            sf_init_normal(xf, &rng, 0, 1);
            pc = sf_patch_pool(&t, xf, &hier, l);
            ref = sf_pool_vertices(&t, sf_unpool_vertices(&t, xf, &hier, l - 1), &hier, l);
            bad |= !pc || !ref || memcmp(pc->data, ref->data, sizeof(float) * pc->size) != 0;
            uf = sf_patch_unpool(&t, pc, &hier, l);
            ref2 = sf_pool_vertices(&t, sf_unpool_vertices(&t, pc, &hier, l), &hier, l - 1);
            bad |= !uf || !ref2 || memcmp(uf->data, ref2->data, sizeof(float) * uf->size) != 0;
        }
    }
    CHECK(!bad && t.error == SF_OK);
    CHECK(sf_patch_pool(&t, sf_tape_zeros(&t, 2, s), &hier, 0) == NULL && t.error == SF_ERR_RANGE);
    sf_tape_release(&t);
}

static sf_tensor *build_pool(sf_tape *t, sf_tensor **in, void *user)
{
    (void)user;
    return sf_patch_unpool(t, sf_patch_pool(t, in[0], &hier, 2), &hier, 2);
}

static void test_pooling_gradients(void)
{
    int s[2];
    sf_tensor *x;
    sf_gradcheck_report rep;
    size_t i;
    s[0] = hier.levels[1].n_patches; s[1] = 2;
    x = sf_tensor_create(&ctx, 2, s, 1);
    /* distinct values 0.05 apart so the max never switches under a 1e-3 step */
    for (i = 0; i < x->size; i++) x->data[i] = 0.05f * (float)((i * 37) % x->size);
    CHECK(sf_gradcheck(&ctx, build_pool, NULL, &x, 1, NULL, &rep) == SF_OK && rep.failed == 0 && rep.checked > 0);
    sf_tensor_destroy(x);
}

int main(void)
{
    if (sf_safetensors_load_file(&ctx, "tests/fixtures/feastconv.safetensors", &fx) != SF_OK) {
        printf("FAIL load_fixtures: %s\n", ctx.message);
        return 1;
    }
    make_hierarchy();
    RUN(test_feastconv_vs_torch_random_graph);
    RUN(test_feastconv_vs_torch_bunny);
    RUN(test_feastconv_vs_torch_copies);
    RUN(test_feastconv_bias_columns);
    RUN(test_feastconv_cleared_grads);
    RUN(test_feastconv_vs_torch_two_threads);
    RUN(test_feastconv_threads_same_bits);
    RUN(test_feastconv_inference_same_bits);
    RUN(test_feastconv_gradients);
    RUN(test_feastconv_rejects_bad_shapes);
    RUN(test_pooling_against_brute_force);
    RUN(test_pooling_gradients);
    sf_patch_hierarchy_free(&hier);
    sf_safetensors_free(&fx);
    sf_context_release(&ctx);
    TEST_MAIN_END();
}
