/* Matching networks: finite-difference gradients of the sparse soft maps, the rotations and the
   five losses, sparse = dense when the candidates cover everything, the identity motion at
   initialization, and the whole network's gradient on a small pair. */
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

static sf_tensor *leaf(int rows, int cols, sf_rng *rng, float lo, float hi)
{
    int sh[2];
    sf_tensor *x;
    sh[0] = rows; sh[1] = cols;
    x = sf_tensor_create(&ctx, cols ? 2 : 1, sh, 1);
    sf_init_uniform(x, rng, lo, hi);
    return x;
}

static int gradcheck_n(sf_gradcheck_fn fn, void *user, sf_tensor **in, int n, double atol, double rtol, int per_input)
{
    sf_gradcheck_options o;
    sf_gradcheck_report rep;
    memset(&o, 0, sizeof o);
    o.max_per_input = per_input; o.atol = atol; o.rtol = rtol; o.seed = 7;
    if (sf_gradcheck(&ctx, fn, user, in, n, &o, &rep) != SF_OK) { printf("  gradcheck: %s\n", ctx.message); return 0; }
    if (rep.failed) printf("  %d of %d failed: input %d [%lu] analytic %g numeric %g\n", rep.failed, rep.checked, rep.worst_input,
                           (unsigned long)rep.worst_index, rep.worst_analytic, rep.worst_numeric);
    return rep.failed == 0 && rep.checked > 0;
}
static int gradcheck(sf_gradcheck_fn fn, void *user, sf_tensor **in, int n, double atol, double rtol)
{
    return gradcheck_n(fn, user, in, n, atol, rtol, 80);
}

/* a random pattern: 13 rows, 11 columns, 0..7 distinct candidates a row (some rows empty) */
typedef struct { int32_t off[14], cols[13 * 8]; } pattern_data;
static void random_pattern(pattern_data *pd, sf_rng *rng)
{
    int r, k, c;
    pd->off[0] = 0;
    for (r = 0; r < 13; r++) {
        int n = (int)sf_rng_below(rng, 8), have = 0;
        for (c = 0; c < 11 && have < n; c++)
            if (sf_rng_below(rng, 11 - c) < (uint32_t)(n - have)) pd->cols[pd->off[r] + have++] = c;
        for (k = 0; k < have / 2; k++) { int32_t s = pd->cols[pd->off[r] + k]; pd->cols[pd->off[r] + k] = pd->cols[pd->off[r] + have - 1 - k]; pd->cols[pd->off[r] + have - 1 - k] = s; }
        pd->off[r + 1] = pd->off[r] + have;
    }
}

static sf_tensor *build_softmax_dot(sf_tape *t, sf_tensor **in, void *user)
{
    sf_sparse_pattern p;
    pattern_data *pd = (pattern_data *)user;
    if (sf_sparse_pattern_build(t, 13, 11, pd->off, pd->cols, &p) != SF_OK) return NULL;
    /* temperature 0.5: logits of O(4), far from float rounding at the step */
    return sf_sparse_softmax_dot(t, in[0], in[1], &p, 0.5f);
}
static sf_tensor *build_sparse_matmul(sf_tape *t, sf_tensor **in, void *user)
{
    sf_sparse_pattern p;
    pattern_data *pd = (pattern_data *)user;
    if (sf_sparse_pattern_build(t, 13, 11, pd->off, pd->cols, &p) != SF_OK) return NULL;
    return sf_sparse_matmul(t, sf_reshape(t, in[0], 1, &p.nnz), &p, in[1]);
}

static void test_sparse_gradients(void)
{
    sf_rng rng;
    pattern_data pd;
    sf_tensor *in[2];
    sf_rng_seed(&rng, 1, 1);
    random_pattern(&pd, &rng);
    CHECK(pd.off[13] > 20);
    in[0] = leaf(13, 5, &rng, -1, 1);
    in[1] = leaf(11, 5, &rng, -1, 1);
    /* smooth, O(1) values: the tolerances of test_tensor.c */
    CHECK(gradcheck(build_softmax_dot, &pd, in, 2, 1e-3, 1e-2));
    sf_tensor_destroy(in[0]); sf_tensor_destroy(in[1]);
    in[0] = leaf(pd.off[13], 0, &rng, 0, 1);
    in[1] = leaf(11, 4, &rng, -1, 1);
    CHECK(gradcheck(build_sparse_matmul, &pd, in, 2, 1e-3, 1e-2));
    sf_tensor_destroy(in[0]); sf_tensor_destroy(in[1]);
}

/* with every column a candidate, the sparse map is softmax(a b^T / tau) and its product the
   dense one's */
static void test_sparse_equals_dense(void)
{
    sf_rng rng;
    sf_tape t;
    sf_sparse_pattern p;
    sf_tensor *a, *b, *v, *w, *d, *yw, *yd;
    int32_t off[10], cols[9 * 7];
    int r, c;
    double worst = 0, worst2 = 0;
    sf_rng_seed(&rng, 2, 2);
    a = leaf(9, 16, &rng, -1, 1); b = leaf(7, 16, &rng, -1, 1); v = leaf(7, 3, &rng, -1, 1);
    for (r = 0; r <= 9; r++) off[r] = r * 7;
    for (r = 0; r < 9; r++) for (c = 0; c < 7; c++) cols[r * 7 + c] = (c * 3 + r) % 7;   /* any order */
    sf_tape_init(&t, &ctx);
    CHECK(sf_sparse_pattern_build(&t, 9, 7, off, cols, &p) == SF_OK);
    w = sf_sparse_softmax_dot(&t, a, b, &p, 0.01f);
    d = sf_softmax(&t, sf_matmul(&t, a, b, 0, 1), 1, 0.01f);
    yw = sf_sparse_matmul(&t, w, &p, v);
    yd = sf_matmul(&t, d, v, 0, 0);
    CHECK(w && d && yw && yd);
    if (w && d && yw && yd) {
        for (r = 0; r < 9; r++) for (c = 0; c < 7; c++) {
            double e = fabs(w->data[r * 7 + c] - d->data[r * 7 + cols[r * 7 + c]]);
            if (e > worst) worst = e;
        }
        for (r = 0; r < 27; r++) if (fabs(yw->data[r] - yd->data[r]) > worst2) worst2 = fabs(yw->data[r] - yd->data[r]);
    }
    /* the same exponentials in another summation order: float rounding */
    CHECK(worst < 1e-6);
    CHECK(worst2 < 1e-5);
    sf_tape_release(&t);
    sf_tensor_destroy(a); sf_tensor_destroy(b); sf_tensor_destroy(v);
}

static sf_tensor *build_rot6d(sf_tape *t, sf_tensor **in, void *u) { (void)u; return sf_rotation_from_6d(t, in[0]); }
static sf_tensor *build_axis_angle(sf_tape *t, sf_tensor **in, void *u) { (void)u; return sf_rotation_from_axis_angle(t, in[0]); }
static sf_tensor *build_rotate(sf_tape *t, sf_tensor **in, void *u) { (void)u; return sf_rotate_rows(t, in[0], in[1]); }

static void test_rotations(void)
{
    sf_rng rng;
    sf_tensor *a, *w, *R, *v;
    sf_tape t;
    sf_tensor *in[2];
    int i, r, c, k;
    double worst = 0;
    sf_rng_seed(&rng, 3, 3);
    a = leaf(8, 6, &rng, -1, 1);
    CHECK(gradcheck(build_rot6d, NULL, &a, 1, 1e-3, 1e-2));
    /* orthonormal with determinant +1 */
    sf_tape_init(&t, &ctx);
    R = sf_rotation_from_6d(&t, a);
    for (i = 0; R && i < 8; i++) {
        const float *M = R->data + 9 * i;
        for (r = 0; r < 3; r++) for (c = 0; c < 3; c++) {
            double s = 0;
            for (k = 0; k < 3; k++) s += M[k * 3 + r] * M[k * 3 + c];
            if (fabs(s - (r == c)) > worst) worst = fabs(s - (r == c));
        }
        CHECK(M[0] * (M[4] * M[8] - M[5] * M[7]) - M[1] * (M[3] * M[8] - M[5] * M[6]) + M[2] * (M[3] * M[7] - M[4] * M[6]) > 0.999);
    }
    CHECK(worst < 1e-6);
    /* axis-angle: large angles and the series near 0 (angles 1e-3 .. 3) */
    w = leaf(8, 3, &rng, -1.7f, 1.7f);
    for (i = 0; i < 3; i++) w->data[i] *= 1e-3f;
    CHECK(gradcheck(build_axis_angle, NULL, &w, 1, 1e-3, 1e-2));
    /* a quarter turn about z sends x to y */
    sf_tape_reset(&t);
    {
        int sh[2] = {1, 3};
        sf_tensor *q = sf_tape_zeros(&t, 2, sh);
        q->data[2] = 1.5707963f;
        R = sf_rotation_from_axis_angle(&t, q);
        CHECK(R && fabs(R->data[0]) < 1e-6 && fabs(R->data[3] - 1) < 1e-6 && fabs(R->data[8] - 1) < 1e-6);
    }
    sf_tape_release(&t);
    in[0] = leaf(6, 9, &rng, -1, 1); in[1] = leaf(6, 3, &rng, -1, 1);
    CHECK(gradcheck(build_rotate, NULL, in, 2, 1e-3, 1e-2));
    sf_tensor_destroy(in[0]); sf_tensor_destroy(in[1]);
    sf_tensor_destroy(a); sf_tensor_destroy(w);
    (void)v;
}


/* --- the five losses ------------------------------------------------------------------------------ */
typedef struct { float dx[5 * 5], dy[6 * 6], cx[5 * 3], cy[6 * 3]; sf_graph g; int32_t off[6], adj[8]; } loss_data;

static void dense_map(sf_tape *t, sf_tensor *logits, sf_assoc_map *m)
{
    memset(m, 0, sizeof *m);
    m->dense = sf_softmax(t, logits, 1, 1);
    m->n_rows = logits->shape[0]; m->n_cols = logits->shape[1];
}
static sf_tensor *cnst(sf_tape *t, int r, int c, const float *d) { int sh[2]; sh[0] = r; sh[1] = c; return sf_tape_from(t, 2, sh, d); }

static sf_tensor *build_geodesic(sf_tape *t, sf_tensor **in, void *user)
{
    loss_data *L = (loss_data *)user;
    sf_assoc_map m;
    dense_map(t, in[0], &m);
    return sf_match_loss_geodesic(t, &m, L->dx, L->dy);
}
static sf_tensor *build_cycle(sf_tape *t, sf_tensor **in, void *user)
{
    loss_data *L = (loss_data *)user;
    sf_assoc_map a, b;
    dense_map(t, in[0], &a); dense_map(t, in[1], &b);
    return sf_match_loss_cycle(t, &a, &b, cnst(t, 5, 3, L->cx));
}
static sf_tensor *build_reconstruction(sf_tape *t, sf_tensor **in, void *user)
{
    loss_data *L = (loss_data *)user;
    sf_assoc_map a;
    dense_map(t, in[0], &a);
    return sf_match_loss_reconstruction(t, &a, cnst(t, 5, 3, L->cx));
}
static sf_tensor *build_matching(sf_tape *t, sf_tensor **in, void *user)
{
    loss_data *L = (loss_data *)user;
    sf_assoc_map a;
    dense_map(t, in[0], &a);
    return sf_match_loss_matching(t, in[1], &a, cnst(t, 6, 3, L->cy));
}
static sf_tensor *build_rigidity(sf_tape *t, sf_tensor **in, void *user)
{
    loss_data *L = (loss_data *)user;
    return sf_match_loss_rigidity(t, &L->g, in[0], sf_rotation_from_6d(t, in[1]), in[2]);
}
static sf_tensor *build_rigidity0(sf_tape *t, sf_tensor **in, void *user)
{
    loss_data *L = (loss_data *)user;
    return sf_match_loss_rigidity(t, &L->g, in[0], NULL, in[2]);
}

static void test_loss_gradients(void)
{
    static const int32_t off[6] = {0, 2, 3, 5, 7, 8}, adj[8] = {1, 2, 0, 0, 3, 2, 4, 3};
    loss_data L;
    sf_rng rng;
    sf_tensor *in[3];
    int i, j;
    sf_rng_seed(&rng, 5, 5);
    for (i = 0; i < 5; i++) for (j = 0; j <= i; j++) L.dx[i * 5 + j] = L.dx[j * 5 + i] = i == j ? 0 : sf_rng_uniform(&rng);
    for (i = 0; i < 6; i++) for (j = 0; j <= i; j++) L.dy[i * 6 + j] = L.dy[j * 6 + i] = i == j ? 0 : sf_rng_uniform(&rng);
    for (i = 0; i < 15; i++) L.cx[i] = sf_rng_uniform(&rng) - 0.5f;
    for (i = 0; i < 18; i++) L.cy[i] = sf_rng_uniform(&rng) - 0.5f;
    memcpy(L.off, off, sizeof off); memcpy(L.adj, adj, sizeof adj);
    L.g.n_nodes = 5; L.g.offsets = L.off; L.g.adj = L.adj; L.g.weights = NULL;
    /* all smooth compositions with O(1) values: the default tolerances of test_tensor.c */
    in[0] = leaf(5, 6, &rng, -2, 2);
    CHECK(gradcheck(build_geodesic, &L, in, 1, 1e-3, 1e-2));
    in[1] = leaf(6, 5, &rng, -2, 2);
    CHECK(gradcheck(build_cycle, &L, in, 2, 1e-3, 1e-2));
    sf_tensor_destroy(in[1]);
    in[1] = leaf(5, 3, &rng, -1, 1);
    CHECK(gradcheck(build_matching, &L, in, 2, 1e-3, 1e-2));
    sf_tensor_destroy(in[0]); sf_tensor_destroy(in[1]);
    in[0] = leaf(5, 5, &rng, -2, 2);
    CHECK(gradcheck(build_reconstruction, &L, in, 1, 1e-3, 1e-2));
    sf_tensor_destroy(in[0]);
    in[0] = leaf(5, 3, &rng, -1, 1); in[1] = leaf(5, 6, &rng, -1, 1); in[2] = leaf(5, 3, &rng, -0.3f, 0.3f);
    CHECK(gradcheck(build_rigidity, &L, in, 3, 1e-3, 1e-2));
    {
        sf_tensor *in0[3];
        in0[0] = in[0]; in0[1] = in[2]; in0[2] = in[2];
        CHECK(gradcheck(build_rigidity0, &L, in0, 3, 1e-3, 1e-2));
    }
    for (i = 0; i < 3; i++) sf_tensor_destroy(in[i]);
}

/* --- the networks on a small pair ------------------------------------------------------------------ */
static void make_pair(sf_mesh *x, sf_mesh *y)
{
    const float c[3] = {0, 0, 0};
    int v;
    CHECK(make_sphere(&ctx, x, 14, 24, 1.0f, c));
    CHECK(make_sphere(&ctx, y, 15, 22, 1.0f, c));
    for (v = 0; v < x->n_vertices; v++) { float *p = x->positions + 3 * v; p[0] *= 1.6f; p[1] *= 0.9f + 0.2f * p[0]; }
    for (v = 0; v < y->n_vertices; v++) { float *p = y->positions + 3 * v; p[0] = 3.2f * p[0] + 5; p[1] *= 1.8f + 0.3f * p[0]; p[2] *= 2; }
}

static void prepare(const sf_mesh *m, sf_match_shape *s, uint64_t seed)
{
    sf_match_shape_options o;
    memset(&o, 0, sizeof o);
    o.counts[0] = 40; o.counts[1] = 12; o.counts[2] = 5; o.seed = seed;
    CHECK(sf_match_shape_prepare(&ctx, m, &o, s) == SF_OK);
}

static void test_shape_prepare(void)
{
    sf_mesh x, y;
    sf_match_shape s;
    double area = 0, c[3] = {0, 0, 0};
    int f, k;
    make_pair(&x, &y);
    prepare(&y, &s, 1);
    for (f = 0; f < s.n_faces; f++) {
        const float *a = s.pos + 3 * s.faces[3 * f], *b = s.pos + 3 * s.faces[3 * f + 1], *d = s.pos + 3 * s.faces[3 * f + 2];
        double e1[3], e2[3], cr[3], A;
        for (k = 0; k < 3; k++) { e1[k] = b[k] - a[k]; e2[k] = d[k] - a[k]; }
        cr[0] = e1[1] * e2[2] - e1[2] * e2[1]; cr[1] = e1[2] * e2[0] - e1[0] * e2[2]; cr[2] = e1[0] * e2[1] - e1[1] * e2[0];
        A = 0.5 * sqrt(cr[0] * cr[0] + cr[1] * cr[1] + cr[2] * cr[2]);
        area += A;
        for (k = 0; k < 3; k++) c[k] += A * (a[k] + b[k] + d[k]) / 3;
    }
    CHECK_NEAR(area, 1, 1e-5);   /* float positions */
    for (k = 0; k < 3; k++) CHECK_NEAR(c[k], 0, 1e-5);
    CHECK(s.n_levels == 4 && s.h.levels[1].n_patches == 40 && s.h.levels[3].n_patches == 5);
    /* members: every vertex once, in its patch */
    for (f = 0; f < 40; f++)
        for (k = s.member_start[1][f]; k < s.member_start[1][f + 1]; k++) CHECK(s.h.levels[1].patch_of_vertex[s.members[1][k]] == f);
    CHECK(s.member_start[1][40] == s.n_vertices);
    sf_match_shape_free(&s);
    sf_mesh_free(&x); sf_mesh_free(&y);
}

typedef struct { sf_matchnet *net; sf_match_shape *x, *y; } net_data;
static sf_tensor *build_net_loss(sf_tape *t, sf_tensor **in, void *user)
{
    net_data *D = (net_data *)user;
    sf_matchnet_output out;
    (void)in;
    if (sf_matchnet_forward(t, D->net, D->x, D->y, 1, &out) != SF_OK) return NULL;
    return sf_matchnet_loss(t, D->net, D->x, D->y, &out, NULL, NULL);
}

static void test_network(void)
{
    sf_mesh x, y;
    sf_match_shape sx, sy;
    sf_matchnet net, dense;
    sf_matchnet_options o;
    sf_matchnet_output out, outd;
    sf_tape t, td;
    sf_tensor *loss, *yw, *yd, *vy, *in[4];
    net_data D;
    double worst = 0;
    int i, sh[2];
    make_pair(&x, &y);
    prepare(&x, &sx, 1); prepare(&y, &sy, 2);
    memset(&o, 0, sizeof o);
    o.widths[0] = 8; o.widths[1] = 8; o.widths[2] = 12; o.widths[3] = 16; o.widths[4] = 16; o.heads = 3;
    o.temperature = 0.2f;   /* smooth enough for finite differences */
    o.topk = 1000;          /* more than the 40 level-1 patches: every vertex a candidate */
    o.seed = 3;
    CHECK(sf_matchnet_init(&ctx, &net, &o) == SF_OK);
    o.topk = -1;            /* dense level 0 */
    CHECK(sf_matchnet_init(&ctx, &dense, &o) == SF_OK);
    sf_tape_init(&t, &ctx); sf_tape_init(&td, &ctx);
    CHECK(sf_matchnet_forward(&t, &net, &sx, &sy, 1, &out) == SF_OK);
    CHECK(sf_matchnet_forward(&td, &dense, &sx, &sy, 1, &outd) == SF_OK);
    CHECK(out.xy[0].w && !out.xy[0].dense && outd.xy[0].dense);
    /* the same maps (sparse covering everything vs dense) */
    sh[0] = sy.n_vertices; sh[1] = 3;
    vy = sf_tape_from(&t, 2, sh, sy.pos);
    yw = sf_assoc_apply(&t, &out.xy[0], vy);
    yd = sf_assoc_apply(&td, &outd.xy[0], vy);
    for (i = 0; yw && yd && i < sx.n_vertices * 3; i++) if (fabs(yw->data[i] - yd->data[i]) > worst) worst = fabs(yw->data[i] - yd->data[i]);
    CHECK(yw && yd && worst < 1e-5);   /* float rounding of sums in different orders */
    /* the deformation starts as the identity */
    worst = 0;
    for (i = 0; i < sx.n_vertices * 3; i++) if (fabs(out.dx[0].moved->data[i] - sx.pos[i]) > worst) worst = fabs(out.dx[0].moved->data[i] - sx.pos[i]);
    CHECK(worst < 1e-6);
    loss = sf_matchnet_loss(&t, &net, &sx, &sy, &out, NULL, NULL);
    CHECK(loss && isfinite(loss->data[0]) && loss->data[0] > 0);
    {
        sf_tensor *ld = sf_matchnet_loss(&td, &dense, &sx, &sy, &outd, NULL, NULL);
        CHECK(ld && fabs(ld->data[0] - loss->data[0]) < 1e-4 * fabs(loss->data[0]));
    }
    sf_tape_release(&t); sf_tape_release(&td);
    /* the whole network's gradient, through both networks and every loss, at a few parameters */
    D.net = &net; D.x = &sx; D.y = &sy;
    in[0] = sf_params_find(&net.params, "assoc.enc.conv0a.lin.weight");
    in[1] = sf_params_find(&net.params, "assoc.dec2.u.weight");
    in[2] = sf_params_find(&net.params, "deform.enc.conv1.lin.weight");
    in[3] = sf_params_find(&net.params, "deform.mlp1.2.bias");
    CHECK(in[0] && in[1] && in[2] && in[3]);
    /* a deep composition of float ops summed over ~1000 terms: looser atol than single ops */
    /* 24 sampled entries each: every forward pass runs both networks on the pair */
    if (in[0] && in[1] && in[2] && in[3]) CHECK(gradcheck_n(build_net_loss, &D, in, 4, 5e-3, 3e-2, 24));
    sf_matchnet_free(&net); sf_matchnet_free(&dense);
    sf_match_shape_free(&sx); sf_match_shape_free(&sy);
    sf_mesh_free(&x); sf_mesh_free(&y);
}

/* --- PyTorch parity (tools/match_models.py; fixtures by tools/gen_matchnet_fixture.sh) -------------- */
/* the parity network: dense level 0, small widths, the last layers non-zero so the deformation moves */
static void parity_setup(sf_matchnet *net, sf_match_shape *sx, sf_match_shape *sy)
{
    sf_mesh x, y;
    sf_matchnet_options o;
    sf_rng rng;
    int k;
    make_pair(&x, &y);
    prepare(&x, sx, 1); prepare(&y, sy, 2);
    memset(&o, 0, sizeof o);
    o.widths[0] = 8; o.widths[1] = 8; o.widths[2] = 12; o.widths[3] = 16; o.widths[4] = 16; o.heads = 3;
    o.temperature = 0.2f; o.topk = -1; o.seed = 11;
    CHECK(sf_matchnet_init(&ctx, net, &o) == SF_OK);
    sf_rng_seed(&rng, 12, 12);
    for (k = 0; k < net->params.count; k++)
        if (strstr(net->params.names[k], ".2.weight")) sf_init_uniform(net->params.tensors[k], &rng, -0.05f, 0.05f);
    sf_mesh_free(&x); sf_mesh_free(&y);
}

static int file_write(void *user, const void *data, size_t size) { return fwrite(data, 1, size, (FILE *)user) != size; }

static int export_pair(const char *path)
{
    sf_matchnet net;
    sf_match_shape sx, sy;
    FILE *f = fopen(path, "wb");
    int ok;
    if (!f) return 1;
    parity_setup(&net, &sx, &sy);
    ok = sf_match_pair_export_to_func(&ctx, &net, &sx, &sy, file_write, f) == SF_OK;
    fclose(f);
    printf("%s: %d + %d vertices, %lu parameters\n", path, sx.n_vertices, sy.n_vertices, (unsigned long)sf_params_num_values(&net.params));
    sf_matchnet_free(&net); sf_match_shape_free(&sx); sf_match_shape_free(&sy);
    return ok ? 0 : 1;
}

/* |a - b| <= atol + rtol * max|b| over a tensor */
static int close_to(const char *what, const float *a, const sf_st_tensor *b, size_t n, double atol, double rtol)
{
    float *ref = (float *)malloc(sizeof(float) * (n ? n : 1));
    double mx = 0, worst = 0;
    size_t i, at = 0;
    int ok;
    if (!ref || !b || b->numel != n || sf_safetensors_read_f32(&ctx, b, ref, n) != SF_OK) { printf("  %s: missing or wrong size in the fixture\n", what); free(ref); return 0; }
    for (i = 0; i < n; i++) if (fabs(ref[i]) > mx) mx = fabs(ref[i]);
    for (i = 0; i < n; i++) if (fabs(a[i] - ref[i]) > worst) { worst = fabs(a[i] - ref[i]); at = i; }
    ok = worst <= atol + rtol * mx;
    if (!ok) printf("  %s: [%lu] %g vs torch %g (max |torch| %g)\n", what, (unsigned long)at, a[at], ref[at], mx);
    free(ref);
    return ok;
}

static void test_torch_parity(void)
{
    sf_matchnet net;
    sf_match_shape sx, sy;
    sf_safetensors st, in;
    sf_matchnet_output out;
    sf_match_loss_terms terms;
    sf_tape t;
    sf_tensor *loss;
    const sf_st_tensor *e;
    int k, ok = 1;
    if (sf_safetensors_load_file(&ctx, "tests/fixtures/matchnet_torch.safetensors", &st) != SF_OK ||
        sf_safetensors_load_file(&ctx, "tests/fixtures/matchnet_pair.safetensors", &in) != SF_OK) {
        printf("  %s\n", ctx.message); CHECK(0); return;
    }
    parity_setup(&net, &sx, &sy);
    /* the fixture was made from this very preparation (same patches, same parameters) */
    e = sf_safetensors_find(&in, "x.1.patch_of_vertex");
    CHECK(e && e->numel == (uint64_t)sx.n_vertices && memcmp(e->data, sx.h.levels[1].patch_of_vertex, 4 * (size_t)sx.n_vertices) == 0);
    CHECK(close_to("x.pos", sx.pos, sf_safetensors_find(&in, "x.pos"), 3 * (size_t)sx.n_vertices, 0, 0));
    CHECK(close_to("assoc.dec1.lin.weight", sf_params_find(&net.params, "assoc.dec1.lin.weight")->data,
                   sf_safetensors_find(&in, "assoc.dec1.lin.weight"), sf_params_find(&net.params, "assoc.dec1.lin.weight")->size, 0, 0));
    sf_tape_init(&t, &ctx);
    CHECK(sf_matchnet_forward(&t, &net, &sx, &sy, 1, &out) == SF_OK);
    loss = sf_matchnet_loss(&t, &net, &sx, &sy, &out, NULL, &terms);
    CHECK(loss != NULL);
    if (loss) {
        sf_params_zero_grad(&net.params);
        CHECK(sf_backward(&t, loss) == SF_OK);
        /* float32 against float32 in another order of summation: relative 1e-4 on the values,
           1e-3 of each tensor's largest gradient (the gradients pass through ~40 layers) */
        CHECK(close_to("loss", loss->data, sf_safetensors_find(&st, "loss"), 1, 0, 1e-4));
        CHECK(close_to("xy1", out.xy[1].dense->data, sf_safetensors_find(&st, "xy1"), out.xy[1].dense->size, 1e-6, 1e-4));
        CHECK(close_to("yx0", out.yx[0].dense->data, sf_safetensors_find(&st, "yx0"), out.yx[0].dense->size, 1e-6, 1e-4));
        CHECK(close_to("dx0.moved", out.dx[0].moved->data, sf_safetensors_find(&st, "dx0.moved"), out.dx[0].moved->size, 1e-6, 1e-4));
        CHECK(close_to("dy1.moved", out.dy[1].moved->data, sf_safetensors_find(&st, "dy1.moved"), out.dy[1].moved->size, 1e-6, 1e-4));
        CHECK(close_to("dx2.rotation", out.dx[2].rotation->data, sf_safetensors_find(&st, "dx2.rotation"), out.dx[2].rotation->size, 1e-6, 1e-4));
        {
            float tv[4];
            int l;
            for (l = 0; l < 4; l++) tv[l] = (float)terms.cycle[l];
            CHECK(close_to("terms.cycle", tv, sf_safetensors_find(&st, "terms.cycle"), 4, 1e-7, 1e-4));
            for (l = 0; l < 4; l++) tv[l] = (float)terms.rigidity[l];
            CHECK(close_to("terms.rigidity", tv, sf_safetensors_find(&st, "terms.rigidity"), 4, 1e-9, 1e-4));
            for (l = 0; l < 4; l++) tv[l] = (float)terms.geodesic[l];
            CHECK(close_to("terms.geodesic", tv, sf_safetensors_find(&st, "terms.geodesic"), 4, 1e-7, 1e-4));
        }
        for (k = 0; k < net.params.count; k++) {
            char name[128];
            snprintf(name, sizeof name, "grad.%s", net.params.names[k]);
            if (!close_to(name, net.params.tensors[k]->grad, sf_safetensors_find(&st, name), net.params.tensors[k]->size, 1e-7, 1e-3)) ok = 0;
        }
        CHECK(ok);
    }
    sf_tape_release(&t);
    sf_safetensors_free(&st); sf_safetensors_free(&in);
    sf_matchnet_free(&net); sf_match_shape_free(&sx); sf_match_shape_free(&sy);
}

int main(int argc, char **argv)
{
    sf_thread_pool *pool = sf_thread_pool_create(2);
    sf_context_set_thread_pool(&ctx, pool);
    if (argc == 3 && strcmp(argv[1], "--export") == 0) return export_pair(argv[2]);
    RUN(test_sparse_gradients);
    RUN(test_sparse_equals_dense);
    RUN(test_rotations);
    RUN(test_loss_gradients);
    RUN(test_shape_prepare);
    RUN(test_network);
    RUN(test_torch_parity);
    sf_context_release(&ctx);
    sf_thread_pool_destroy(pool);
    TEST_MAIN_END();
}
