/* Geodesics & patches: Dijkstra against Bellman-Ford, incremental FPS against recomputing full
   distance maps, Voronoi cells, patch graphs and overlap pairs against brute force, several
   components, clamping, center distances. */
#define SF_THREADS
#define SHAPEFLOW_IMPLEMENTATION
#include "../shapeflow.h"
#include <math.h>
#include <stdio.h>
#include <string.h>
#include "sf_test.h"
#include "mesh_shapes.h"
#include <stdlib.h>

static sf_context ctx;

/* A random symmetric graph with n nodes, about deg neighbors each, some isolated nodes. */
static void random_graph(sf_graph *g, int n, int deg, sf_rng *rng, int zero_weights)
{
    int *cnt = (int *)calloc((size_t)n * n, sizeof(int)), i, j, e = 0;
    double *w = (double *)calloc((size_t)n * n, sizeof(double));
    for (i = 0; i < n * deg / 2; i++) {
        int a = (int)sf_rng_below(rng, (uint32_t)n), b = (int)sf_rng_below(rng, (uint32_t)n);
        double len = zero_weights && sf_rng_below(rng, 5) == 0 ? 0.0 : 0.1 + sf_rng_uniform_double(rng);
        if (a == b || a < 3 || b < 3) continue;          /* nodes 0..2 stay isolated */
        if (!cnt[a * n + b]) { cnt[a * n + b] = cnt[b * n + a] = 1; w[a * n + b] = w[b * n + a] = len; }
    }
    g->n_nodes = n;
    g->offsets = (int32_t *)malloc(sizeof(int32_t) * (size_t)(n + 1));
    for (i = 0; i < n; i++) for (j = 0; j < n; j++) e += cnt[i * n + j];
    g->adj = (int32_t *)malloc(sizeof(int32_t) * (size_t)(e + 1));
    g->weights = (double *)malloc(sizeof(double) * (size_t)(e + 1));
    e = 0;
    for (i = 0; i < n; i++) {
        g->offsets[i] = e;
        for (j = 0; j < n; j++) if (cnt[i * n + j]) { g->adj[e] = j; g->weights[e++] = w[i * n + j]; }
    }
    g->offsets[n] = e;
    free(cnt); free(w);
}

/* Bellman-Ford from a set of sources: (distance, source index) minimized lexicographically. */
static void bellman_ford(const sf_graph *g, const int32_t *src, int ns, double *d, int32_t *lab)
{
    int i, changed = 1, v, j;
    for (i = 0; i < g->n_nodes; i++) { d[i] = INFINITY; lab[i] = -1; }
    for (i = 0; i < ns; i++) if (lab[src[i]] < 0) { d[src[i]] = 0; lab[src[i]] = i; }
    while (changed) {
        changed = 0;
        for (v = 0; v < g->n_nodes; v++)
            for (j = g->offsets[v]; j < g->offsets[v + 1]; j++) {
                int u = g->adj[j];
                double nd = d[v] + g->weights[j];
                if (lab[v] >= 0 && (nd < d[u] || (nd == d[u] && lab[v] < lab[u]))) { d[u] = nd; lab[u] = lab[v]; changed = 1; }
            }
    }
}

static void test_dijkstra_vs_bellman_ford(void)
{
    int trial, bad = 0;
    for (trial = 0; trial < 40; trial++) {
        sf_graph g;
        sf_rng rng;
        int n = 20 + trial * 3, ns = 1 + trial % 4, i;
        int32_t src[4], *lab1, *lab2;
        double *d1, *d2;
        sf_rng_seed(&rng, (uint64_t)trial, 1);
        random_graph(&g, n, 3 + trial % 5, &rng, trial % 2);
        for (i = 0; i < ns; i++) src[i] = (int32_t)sf_rng_below(&rng, (uint32_t)n);
        d1 = (double *)malloc(sizeof(double) * (size_t)n); d2 = (double *)malloc(sizeof(double) * (size_t)n);
        lab1 = (int32_t *)malloc(sizeof(int32_t) * (size_t)n); lab2 = (int32_t *)malloc(sizeof(int32_t) * (size_t)n);
        CHECK(sf_dijkstra(&ctx, &g, src, ns, d1, lab1) == SF_OK);
        bellman_ford(&g, src, ns, d2, lab2);
        /* both add the same float lengths along shortest paths: equal bit for bit */
        for (i = 0; i < n; i++) bad |= !(d1[i] == d2[i]) || lab1[i] != lab2[i];
        for (i = 0; i < 3; i++) bad |= !(isinf(d1[i]) || d1[i] == 0);   /* isolated: unreachable */
        free(d1); free(d2); free(lab1); free(lab2);
        sf_graph_free(&g);
    }
    CHECK(!bad);
}

static void test_dijkstra_rejects_bad_input(void)
{
    sf_graph g;
    sf_rng rng;
    double d[30];
    int32_t src = 40;
    sf_rng_seed(&rng, 1, 1);
    random_graph(&g, 30, 4, &rng, 0);
    CHECK(sf_dijkstra(&ctx, &g, &src, 1, d, NULL) == SF_ERR_RANGE && strstr(ctx.message, "source 40"));
    src = 5;
    g.weights[0] = -1;
    CHECK(sf_dijkstra(&ctx, &g, &src, 1, d, NULL) == SF_ERR_RANGE && strstr(ctx.message, "negative"));
    g.weights[0] = 1;
    g.adj[0] = 99;
    CHECK(sf_dijkstra(&ctx, &g, &src, 1, d, NULL) == SF_ERR_RANGE && strstr(ctx.message, "neighbor 99"));
    sf_graph_free(&g);
}

/* FPS the slow way: a full distance map per center, U = min(U, D), argmax with the tie rule. */
static void naive_fps(const sf_graph *g, int k, int start, int32_t *centers, double *u)
{
    int n = g->n_nodes, i, c;
    double *d = (double *)malloc(sizeof(double) * (size_t)n);
    for (i = 0; i < n; i++) u[i] = INFINITY;
    for (c = 0; c < k; c++) {
        int best = 0;
        if (c == 0) best = start;
        else for (i = 1; i < n; i++) if (u[i] > u[best]) best = i;   /* strict: smallest index wins ties */
        centers[c] = best;
        sf_dijkstra(&ctx, g, &centers[c], 1, d, NULL);
        for (i = 0; i < n; i++) if (d[i] < u[i]) u[i] = d[i];
    }
    free(d);
}

static void test_incremental_fps_matches_naive(void)
{
    sf_mesh m, s2;
    sf_graph g;
    const float c0[3] = {0, 0, 0}, c1[3] = {3, 0, 0};
    int trial, bad = 0;
    make_sphere(&ctx, &m, 18, 24, 1.0f, c0);       /* 410 vertices, many equal distances */
    make_sphere(&ctx, &s2, 5, 6, 0.3f, c1);
    mesh_append(&ctx, &m, &s2);                    /* and a second component */
    sf_mesh_graph(&ctx, &m, &g);
    for (trial = 0; trial < 4; trial++) {
        int k = trial == 3 ? g.n_nodes : 60 + 100 * trial, start = trial * 37 % g.n_nodes, i;
        int32_t *ca = (int32_t *)malloc(sizeof(int32_t) * (size_t)k), *cb = (int32_t *)malloc(sizeof(int32_t) * (size_t)k);
        double *ua = (double *)malloc(sizeof(double) * (size_t)g.n_nodes), *ub = (double *)malloc(sizeof(double) * (size_t)g.n_nodes);
        int32_t *lab = (int32_t *)malloc(sizeof(int32_t) * (size_t)g.n_nodes);
        CHECK(sf_farthest_point_sampling(&ctx, &g, k, start, ca, ua, lab) == SF_OK);
        naive_fps(&g, k, start, cb, ub);
        for (i = 0; i < k; i++) bad |= ca[i] != cb[i];
        for (i = 0; i < g.n_nodes; i++) bad |= !(ua[i] == ub[i]);
        if (bad) printf("  trial %d: centers or distance maps differ\n", trial);
        /* the second component (vertices after the first sphere) gets the second center */
        bad |= ca[1] < m.n_vertices - s2.n_vertices;
        free(ca); free(cb); free(ua); free(ub); free(lab);
    }
    CHECK(!bad);
    sf_graph_free(&g);
    sf_mesh_free(&m);
    sf_mesh_free(&s2);
}

static void test_fps_tie_rule(void)
{
    /* a path 0-1-2-3-4 with unit lengths, start in the middle: both ends are at distance 2,
       the smaller index (0) comes first, then 4 */
    int32_t off[6] = {0, 1, 3, 5, 7, 8}, adj[8] = {1, 0, 2, 1, 3, 2, 4, 3}, centers[3];
    double w[8] = {1, 1, 1, 1, 1, 1, 1, 1};
    sf_graph g;
    g.n_nodes = 5; g.offsets = off; g.adj = adj; g.weights = w;
    CHECK(sf_farthest_point_sampling(&ctx, &g, 3, 2, centers, NULL, NULL) == SF_OK);
    CHECK(centers[0] == 2 && centers[1] == 0 && centers[2] == 4);
    CHECK(sf_farthest_point_sampling(&ctx, &g, 6, 2, centers, NULL, NULL) == SF_ERR_RANGE);
}

static void check_hierarchy(const sf_graph *g, const sf_patch_hierarchy *h, int *bad)
{
    int l, i, j, n = g->n_nodes;
    double *d = (double *)malloc(sizeof(double) * (size_t)n), *best = (double *)malloc(sizeof(double) * (size_t)n);
    int32_t *bl = (int32_t *)malloc(sizeof(int32_t) * (size_t)n);
    for (l = 1; l < h->n_levels; l++) {
        const sf_patch_level *L = &h->levels[l], *F = &h->levels[l - 1];
        int np = L->n_patches, nf = F->n_patches, c;
        unsigned char *adj = (unsigned char *)calloc((size_t)np * np, 1), *ov = (unsigned char *)calloc((size_t)np * nf, 1);
        int n_adj = 0, n_ov = 0;
        /* Voronoi cells by brute force: one full Dijkstra per center, ties to the earlier center */
        for (i = 0; i < n; i++) { best[i] = INFINITY; bl[i] = -1; }
        for (c = 0; c < np; c++) {
            sf_dijkstra(&ctx, g, &L->centers[c], 1, d, NULL);
            for (i = 0; i < n; i++) if (d[i] < best[i]) { best[i] = d[i]; bl[i] = c; }
            /* center distances: the row of this center */
            if (L->center_dist)
                for (j = 0; j < np; j++) {
                    double want = d[L->centers[j]], got = L->center_dist[(size_t)c * np + j];
                    if (!(got == want || fabs(got - want) <= 1e-12 * want)) *bad |= 1;
                    if (got != L->center_dist[(size_t)j * np + c]) *bad |= 2;      /* exactly symmetric */
                }
        }
        for (i = 0; i < n; i++) if (L->patch_of_vertex[i] != bl[i]) *bad |= 4;
        /* the centers are the first np of the finest level's (one FPS run) */
        for (c = 0; c < np; c++) if (L->centers[c] != h->levels[1].centers[c]) *bad |= 8;
        /* patch graph and overlap pairs by brute force */
        for (i = 0; i < n; i++) {
            int p = L->patch_of_vertex[i];
            if (!ov[(size_t)p * nf + F->patch_of_vertex[i]]) { ov[(size_t)p * nf + F->patch_of_vertex[i]] = 1; n_ov++; }
            for (j = g->offsets[i]; j < g->offsets[i + 1]; j++) {
                int q = L->patch_of_vertex[g->adj[j]];
                if (q != p && !adj[(size_t)p * np + q]) { adj[(size_t)p * np + q] = 1; n_adj++; }
            }
        }
        if (L->graph.offsets[np] != n_adj || L->n_overlap != n_ov) *bad |= 16;
        for (c = 0; c < np; c++)
            for (j = L->graph.offsets[c]; j < L->graph.offsets[c + 1]; j++) {
                if (!adj[(size_t)c * np + L->graph.adj[j]]) *bad |= 32;
                if (j > L->graph.offsets[c] && L->graph.adj[j] <= L->graph.adj[j - 1]) *bad |= 32;   /* sorted, unique */
            }
        for (i = 0; i < L->n_overlap; i++) {
            if (!ov[(size_t)L->overlap_coarse[i] * nf + L->overlap_fine[i]]) *bad |= 64;
            if (i && (L->overlap_coarse[i] < L->overlap_coarse[i - 1] ||
                      (L->overlap_coarse[i] == L->overlap_coarse[i - 1] && L->overlap_fine[i] <= L->overlap_fine[i - 1]))) *bad |= 64;
        }
        free(adj); free(ov);
    }
    free(d); free(best); free(bl);
}

static void test_hierarchy_against_brute_force(void)
{
    sf_mesh m, s2;
    sf_graph g;
    sf_patch_hierarchy h;
    sf_patch_options o;
    const float c0[3] = {0, 0, 0}, c1[3] = {3, 0, 0};
    int bad = 0;
    make_sphere(&ctx, &m, 16, 20, 1.0f, c0);
    make_sphere(&ctx, &s2, 6, 7, 0.3f, c1);
    mesh_append(&ctx, &m, &s2);
    sf_mesh_graph(&ctx, &m, &g);
    memset(&o, 0, sizeof o);
    o.n_levels = 3; o.counts[0] = 120; o.counts[1] = 30; o.counts[2] = 8; o.seed = 5;
    CHECK(sf_patch_hierarchy_build(&ctx, &g, &o, &h) == SF_OK);
    CHECK(h.n_levels == 4 && h.n_components == 2 && !h.clamped && h.levels[3].n_patches == 8);
    CHECK(h.levels[0].n_patches == g.n_nodes && h.levels[0].center_dist == NULL);
    check_hierarchy(&g, &h, &bad);
    if (bad) printf("  hierarchy mismatch, flags %d\n", bad);
    CHECK(!bad);
    sf_patch_hierarchy_free(&h);
    sf_graph_free(&g);
    sf_mesh_free(&m);
    sf_mesh_free(&s2);
}

static void test_components_and_clamping(void)
{
    sf_mesh m, s;
    sf_graph g;
    sf_patch_hierarchy h;
    sf_patch_options o;
    float c[3] = {0, 0, 0};
    int k, bad = 0, l;
    make_sphere(&ctx, &m, 3, 4, 1.0f, c);            /* 10 vertices */
    for (k = 1; k < 4; k++) { c[0] = 3.0f * k; make_sphere(&ctx, &s, 3, 4, 1.0f, c); mesh_append(&ctx, &m, &s); sf_mesh_free(&s); }
    sf_mesh_graph(&ctx, &m, &g);                     /* 40 vertices in 4 components */
    memset(&o, 0, sizeof o);                         /* defaults 800, 200, 50 */
    o.use_start_vertex = 1;
    o.start_vertex = 25;
    CHECK(sf_patch_hierarchy_build(&ctx, &g, &o, &h) == SF_OK);
    CHECK(h.clamped && h.n_components == 4 && h.levels[1].requested == 800 && h.levels[1].n_patches == 40 && h.levels[3].n_patches == 40);
    CHECK(h.levels[1].centers[0] == 25);
    sf_patch_hierarchy_free(&h);
    /* fewer patches than components: raised to one per component */
    o.n_levels = 2; o.counts[0] = 6; o.counts[1] = 2;
    CHECK(sf_patch_hierarchy_build(&ctx, &g, &o, &h) == SF_OK);
    CHECK(h.clamped && h.levels[2].n_patches == 4 && h.levels[2].requested == 2);
    for (l = 1; l < h.n_levels; l++) {
        int seen[4] = {0, 0, 0, 0}, i;
        for (i = 0; i < h.levels[l].n_patches; i++) seen[h.levels[l].centers[i] / 10] = 1;
        bad |= !(seen[0] && seen[1] && seen[2] && seen[3]);
    }
    CHECK(!bad);
    check_hierarchy(&g, &h, &bad);
    CHECK(!bad);
    sf_patch_hierarchy_free(&h);
    o.counts[0] = 5; o.counts[1] = 9;
    CHECK(sf_patch_hierarchy_build(&ctx, &g, &o, &h) == SF_ERR_RANGE && strstr(ctx.message, "more patches"));
    o.counts[1] = 2; o.start_vertex = 40;
    CHECK(sf_patch_hierarchy_build(&ctx, &g, &o, &h) == SF_ERR_RANGE && strstr(ctx.message, "start vertex 40"));
    sf_graph_free(&g);
    sf_mesh_free(&m);
}

static void test_center_distances_threads_and_seed(void)
{
    sf_mesh m;
    sf_graph g;
    sf_patch_hierarchy a, b, c;
    sf_patch_options o;
    sf_context pooled = {SF_OK, {0}, NULL, NULL, NULL, 0, NULL, NULL, 0, 0};
    sf_thread_pool *pool = sf_thread_pool_create(2);
    const float c0[3] = {0, 0, 0};
    int l;
    make_sphere(&ctx, &m, 20, 30, 1.0f, c0);
    sf_mesh_graph(&ctx, &m, &g);
    memset(&o, 0, sizeof o);
    o.n_levels = 2; o.counts[0] = 100; o.counts[1] = 20; o.seed = 9;
    sf_context_set_thread_pool(&pooled, pool);
    CHECK(sf_patch_hierarchy_build(&ctx, &g, &o, &a) == SF_OK);
    CHECK(sf_patch_hierarchy_build(&pooled, &g, &o, &b) == SF_OK);
    o.seed = 10;
    CHECK(sf_patch_hierarchy_build(&ctx, &g, &o, &c) == SF_OK);
    for (l = 1; l < 3; l++) {
        size_t nn = (size_t)a.levels[l].n_patches * a.levels[l].n_patches;
        CHECK(memcmp(a.levels[l].center_dist, b.levels[l].center_dist, nn * sizeof(double)) == 0);
        CHECK(memcmp(a.levels[l].patch_of_vertex, b.levels[l].patch_of_vertex, sizeof(int32_t) * (size_t)g.n_nodes) == 0);
    }
    CHECK(a.levels[1].centers[0] != c.levels[1].centers[0]);  /* another seed, another start */
    /* level 2's matrix is the top-left block of level 1's */
    CHECK(a.levels[2].center_dist[1 * 20 + 7] == a.levels[1].center_dist[1 * 100 + 7]);
    sf_patch_hierarchy_free(&a); sf_patch_hierarchy_free(&b); sf_patch_hierarchy_free(&c);
    sf_thread_pool_destroy(pool);
    sf_context_release(&pooled);
    sf_graph_free(&g);
    sf_mesh_free(&m);
}

int main(void)
{
    RUN(test_dijkstra_vs_bellman_ford);
    RUN(test_dijkstra_rejects_bad_input);
    RUN(test_incremental_fps_matches_naive);
    RUN(test_fps_tie_rule);
    RUN(test_hierarchy_against_brute_force);
    RUN(test_components_and_clamping);
    RUN(test_center_distances_threads_and_seed);
    sf_context_release(&ctx);
    TEST_MAIN_END();
}
