/* The flow system: the nearest point of a mesh against brute force, the kNN database against a
   brute-force scan, flow models through a file and back (and refused when corrupt), intentions by
   name, the voxels deform sees against the dataset's own, and sf_flow_deform end to end with
   networks whose flow is known exactly (zero, a constant, NaN), and the point loss against the
   evaluation's FFD and central differences. */
#define SHAPEFLOW_IMPLEMENTATION
#include "../shapeflow.h"
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include "sf_test.h"
#include "mesh_shapes.h"

static sf_context ctx0(void)
{
    sf_context c = {SF_OK, {0}, NULL, NULL, NULL, 0, NULL, NULL, 0, 0};
    return c;
}

/* 400 points in and around a procedural chair: the BVH's nearest point has the brute-force
   distance over all faces, and its face and barycentric coordinates give a point at that
   distance; a max_dist below the distance finds nothing. */
static void test_bvh_nearest(void)
{
    sf_context ctx = ctx0();
    sf_shape_params p;
    sf_mesh m = {0, 0, NULL, NULL, NULL, NULL};
    sf_bvh bvh;
    sf_rng rng;
    int i, misses = 0;
    double worst = 0, worst_point = 0;
    sf_rng_seed(&rng, 7, 0);
    CHECK(sf_flow_base_shape(&ctx, 1, SF_SHAPE_CHAIR, 0, &p) == SF_OK);
    CHECK(sf_shape_build(&ctx, &p, &m, NULL) == SF_OK);
    CHECK(sf_bvh_build(&ctx, &m, &bvh) == SF_OK);
    for (i = 0; i < 400; i++) {
        float q[3], on[3];
        sf_ray_hit hit;
        double brute;
        int k;
        const int32_t *F;
        for (k = 0; k < 3; k++) q[k] = 1.4f * (sf_rng_uniform(&rng) - 0.5f);
        if (i < 100) memcpy(q, m.positions + 3 * (size_t)sf_rng_below(&rng, (uint32_t)m.n_vertices), sizeof q);   /* on the surface */
        brute = mesh_distance(&m, q);
        if (!sf_bvh_nearest(&bvh, q, 0, &hit)) { misses++; continue; }
        if (fabs(hit.t - brute) > worst) worst = fabs(hit.t - brute);
        F = m.faces + 3 * (size_t)hit.face;
        for (k = 0; k < 3; k++) on[k] = hit.bary[0] * m.positions[3 * F[0] + k] + hit.bary[1] * m.positions[3 * F[1] + k] + hit.bary[2] * m.positions[3 * F[2] + k];
        {
            double dx = on[0] - q[0], dy = on[1] - q[1], dz = on[2] - q[2], d = sqrt(dx * dx + dy * dy + dz * dz);
            if (fabs(d - hit.t) > worst_point) worst_point = fabs(d - hit.t);
        }
        if (brute > 1e-3) CHECK(!sf_bvh_nearest(&bvh, q, (float)(0.9 * brute), &hit));
    }
    CHECK(misses == 0);
    /* float coordinates below 1 and float barycentric weights: a few ulps of 1e-7 */
    CHECK(worst < 2e-6);
    CHECK(worst_point < 2e-6);
    sf_bvh_free(&bvh);
    sf_mesh_free(&m);
}

static double brute_mean_nn(const float *q, int nq, const float *e, int ne)
{
    double s = 0;
    int i, j;
    for (i = 0; i < nq; i++) {
        double best = 1e300;
        for (j = 0; j < ne; j++) {
            double dx = q[3 * i] - e[3 * j], dy = q[3 * i + 1] - e[3 * j + 1], dz = q[3 * i + 2] - e[3 * j + 2], d = dx * dx + dy * dy + dz * dz;
            if (d < best) best = d;
        }
        s += sqrt(best);
    }
    return s / nq;
}

/* 300 entries of 20 to 300 points (clusters around a random center, so distances differ), three
   intentions: every query's k nearest entries of its intention, in order, with their distances,
   are those of a brute-force scan; the weights are 1 / d normalized; with the default query
   subsample the answer is the brute force over those very points. */
static void test_knn_against_brute_force(void)
{
    sf_context ctx = ctx0();
    sf_flow_knn db;
    sf_rng rng;
    enum { NE = 300, MAXP = 300 };
    static float pts[NE][MAXP * 3];
    static int np[NE], key[NE];
    float intents[3][SF_FLOW_ATTRIBUTES] = {{1, .5f, .5f, .5f, .5f}, {0, .5f, .5f, .5f, .5f}, {.5f, .5f, 1, .5f, .5f}};
    int e, i, qn, worst_rank = 0;
    double worst = 0;
    memset(&db, 0, sizeof db);
    db.max_query_points = -1;
    sf_rng_seed(&rng, 11, 0);
    for (e = 0; e < NE; e++) {
        float c[3];
        int k;
        for (k = 0; k < 3; k++) c[k] = sf_rng_uniform(&rng) - 0.5f;
        np[e] = 20 + (int)sf_rng_below(&rng, MAXP - 20);
        key[e] = (int)sf_rng_below(&rng, 3);
        for (i = 0; i < np[e]; i++) for (k = 0; k < 3; k++) pts[e][3 * i + k] = c[k] + 0.2f * (sf_rng_uniform(&rng) - 0.5f);
        CHECK(sf_flow_knn_add(&ctx, &db, pts[e], np[e], intents[key[e]], 1000 + e) == SF_OK);
    }
    for (qn = 0; qn < 20; qn++) {
        float q[600 * 3];
        int n = 50 + 25 * qn, kq = 1 + qn % 12, k, want = (int)sf_rng_below(&rng, 3), order[NE], no = 0, a, b;
        double d[NE], wsum = 0;
        sf_flow_knn_result r;
        float c[3];
        for (k = 0; k < 3; k++) c[k] = sf_rng_uniform(&rng) - 0.5f;
        for (i = 0; i < n; i++) for (k = 0; k < 3; k++) q[3 * i + k] = c[k] + 0.25f * (sf_rng_uniform(&rng) - 0.5f);
        CHECK(sf_flow_knn_query(&ctx, &db, q, n, intents[want], kq, &r) == SF_OK);
        for (e = 0; e < NE; e++) if (key[e] == want) { d[e] = brute_mean_nn(q, n, pts[e], np[e]); order[no++] = e; }
        for (a = 1; a < no; a++) for (b = a; b > 0 && d[order[b - 1]] > d[order[b]]; b--) { int t = order[b]; order[b] = order[b - 1]; order[b - 1] = t; }
        CHECK(r.n == (kq < no ? kq : no));
        CHECK(r.visited == no);
        for (i = 0; i < r.n; i++) {
            if (r.id[i] != 1000 + order[i]) worst_rank++;
            if (fabs(r.distance[i] - d[order[i]]) > worst) worst = fabs(r.distance[i] - d[order[i]]);
            wsum += 1.0 / d[order[i]];
        }
        for (i = 0; i < r.n; i++) CHECK_NEAR(r.weight[i], 1.0 / d[order[i]] / wsum, 1e-6);
    }
    CHECK(worst_rank == 0);
    /* the sums run in double; the tree search compares float squared distances */
    CHECK(worst < 1e-6);
    /* the default subsample: the brute force over the 256 evenly spread query points */
    {
        float q[1024 * 3], sub[256 * 3];
        sf_flow_knn_result r;
        int best = -1;
        double bd = 1e300;
        for (i = 0; i < 3 * 1024; i++) q[i] = 0.6f * (sf_rng_uniform(&rng) - 0.5f);
        for (i = 0; i < 256; i++) memcpy(sub + 3 * i, q + 3 * (i * 1024 / 256), 12);
        db.max_query_points = 0;
        CHECK(sf_flow_knn_query(&ctx, &db, q, 1024, intents[0], 1, &r) == SF_OK);
        for (e = 0; e < NE; e++) if (key[e] == 0) { double x = brute_mean_nn(sub, 256, pts[e], np[e]); if (x < bd) { bd = x; best = e; } }
        CHECK(r.n == 1 && r.id[0] == 1000 + best);
        CHECK_NEAR(r.distance[0], bd, 1e-6);
    }
    /* bad arguments are errors, not crashes */
    {
        sf_flow_knn_result r;
        float nanp[3] = {0, NAN, 0};
        CHECK(sf_flow_knn_query(&ctx, &db, pts[0], 10, intents[0], 0, &r) == SF_ERR_INVALID);
        CHECK(sf_flow_knn_query(&ctx, &db, pts[0], 0, intents[0], 3, &r) == SF_ERR_INVALID);
        CHECK(sf_flow_knn_add(&ctx, &db, nanp, 1, intents[0], 1) == SF_ERR_INVALID);
    }
    sf_flow_knn_free(&db);
    sf_context_release(&ctx);
}

static int buf_write(void *user, const void *data, size_t size) { return sft_buf_write(user, data, size); }

/* equal values (memcmp would tell -0 from the +0 that -0 + 0 gives) */
static int same_values(const float *a, const float *b, size_t n)
{
    size_t i;
    for (i = 0; i < n; i++) if (a[i] != b[i]) return 0;
    return 1;
}

static sf_flow_layer *output_layer(sf_flownet *net)
{
    int i;
    for (i = 0; i < net->n_layers; i++) if (net->layers[i].role == SF_FLOW_ROLE_OUTPUT) return &net->layers[i];
    return NULL;
}

/* A model through memory and back: every tensor bit for bit, the metadata; a file with another
   format tag, a category's wrong attribute list, a truncated or a missing tensor is refused with a
   message, and nothing is half-loaded. */
static void test_model_file(void)
{
    sf_context ctx = ctx0();
    sf_flow_model m, back;
    sf_flownet_options no;
    sft_buf buf;
    const char *extra[2] = {"best_step", "17"};
    int i, same = 1;
    memset(&no, 0, sizeof no);
    memset(&buf, 0, sizeof buf);
    no.seed = 5;
    CHECK(sf_flow_model_init(&ctx, &m, SF_FLOW_F1_16, SF_SHAPE_SHOE, SF_FFD_BERNSTEIN, &no) == SF_OK);
    m.types = 1 << SF_FLOW_DATA_SCAN;
    m.steps = 1234;
    snprintf(m.dataset, sizeof m.dataset, "{\"seed\":9}");
    m.net.buffers.tensors[0]->data[0] = 0.25f;
    CHECK(sf_flow_model_save_to_func(&ctx, &m, extra, 1, buf_write, &buf) == SF_OK);
    CHECK(sf_flow_model_load_memory(&ctx, buf.p, buf.len, "mem", 0, &back) == SF_OK);
    CHECK(back.net.arch == SF_FLOW_F1_16 && back.category == SF_SHAPE_SHOE && back.basis == SF_FFD_BERNSTEIN);
    CHECK(back.types == (1 << SF_FLOW_DATA_SCAN) && back.steps == 1234 && strcmp(back.dataset, "{\"seed\":9}") == 0);
    CHECK(back.cube.lo[0] == -0.5f && back.cube.hi[2] == 0.5f && back.flow_unit == 1.0f / 16);
    CHECK(back.net.params.count == m.net.params.count && back.net.buffers.count == m.net.buffers.count);
    for (i = 0; i < m.net.params.count; i++)
        if (memcmp(m.net.params.tensors[i]->data, back.net.params.tensors[i]->data, sizeof(float) * m.net.params.tensors[i]->size) != 0) same = 0;
    for (i = 0; i < m.net.buffers.count; i++)
        if (memcmp(m.net.buffers.tensors[i]->data, back.net.buffers.tensors[i]->data, sizeof(float) * m.net.buffers.tensors[i]->size) != 0) same = 0;
    CHECK(same);
    CHECK(back.net.params.tensors[0]->grad == NULL);   /* loaded for inference: no gradient buffers */
    sf_flow_model_free(&back);
    {
        /* corrupt copies: the format tag, an attribute name, the tail */
        unsigned char *c = (unsigned char *)malloc(buf.len);
        size_t j;
        char *hit;
        memcpy(c, buf.p, buf.len);
        hit = strstr((char *)c + 8, "shapeflow-flow-model/1");
        CHECK(hit != NULL);
        if (hit) { hit[15] = 'X'; CHECK(sf_flow_model_load_memory(&ctx, c, buf.len, "mem", 0, &back) == SF_ERR_FORMAT); CHECK(strstr(ctx.message, "not a flow model") != NULL); }
        memcpy(c, buf.p, buf.len);
        for (j = 8; j + 8 < buf.len && j < 200000; j++) if (memcmp(c + j, "durable", 7) == 0) { c[j] = 'D'; break; }
        CHECK(sf_flow_model_load_memory(&ctx, c, buf.len, "mem", 0, &back) == SF_ERR_FORMAT);
        CHECK(strstr(ctx.message, "attributes") != NULL);
        CHECK(sf_flow_model_load_memory(&ctx, buf.p, buf.len - 1000, "mem", 0, &back) != SF_OK);
        CHECK(back.net.params.count == 0);
        free(c);
    }
    free(buf.p);
    sf_flow_model_free(&m);
    sf_context_release(&ctx);
}

static void test_intentions(void)
{
    sf_context ctx = ctx0();
    float v[SF_FLOW_ATTRIBUTES];
    CHECK(sf_flow_intention_parse(&ctx, SF_SHAPE_CHAIR, "comfortable+,sturdy-", v) == SF_OK);
    CHECK(v[0] == 1.0f && v[1] == 0.5f && v[2] == 0.5f && v[3] == 0.5f && v[4] == 0.0f);
    CHECK(sf_flow_intention_parse(&ctx, SF_SHAPE_CAR, "sporty,compact-", v) == SF_OK);
    CHECK(v[1] == 1.0f && v[2] == 0.0f && v[0] == 0.5f);
    CHECK(sf_flow_intention_parse(&ctx, SF_SHAPE_CHAIR, "sporty+", v) == SF_ERR_INVALID);
    CHECK(strstr(ctx.message, "comfortable,ergonomic,elegant,antique,sturdy") != NULL);
    CHECK(sf_flow_intention_parse(&ctx, SF_SHAPE_CHAIR, "", v) == SF_ERR_INVALID);
    CHECK(sf_flow_intention_parse(&ctx, SF_SHAPE_CHAIR, "+", v) == SF_ERR_INVALID);
    CHECK(sf_flow_intention_parse(&ctx, 9, "comfortable", v) == SF_ERR_INVALID);
}

/* What deform feeds the network is what the dataset trained it on: a mesh sample's occupancy and a
   point-set sample's occupancy (its input points are its evaluation points), voxel for voxel. */
static void test_deform_sees_the_dataset_voxels(void)
{
    sf_context ctx = ctx0();
    sf_flow_samples s;
    sf_flow_data_options o;
    sf_flow_shard sh;
    sft_buf buf;
    sf_cube cube;
    const int R = 16;
    size_t nv = (size_t)R * R * R, v;
    float *a = (float *)malloc(sizeof(float) * nv), *b = (float *)malloc(sizeof(float) * nv);
    int i, test_id = -1, mesh_ok = 0, points_ok = 0, seen_mesh = 0, seen_points = 0;
    memset(&s, 0, sizeof s);
    memset(&o, 0, sizeof o);
    memset(&buf, 0, sizeof buf);
    o.res = R; o.n_shapes = 10; o.seed = 4; o.n_points = 500; o.n_fit_points = 1024; o.types = 3;
    for (i = 0; i < 10 && test_id < 0; i++) if (sf_flow_split_of(4, SF_SHAPE_CAR, 10, i) == SF_FLOW_SPLIT_TEST) test_id = i;
    CHECK(test_id >= 0);
    CHECK(sf_flow_samples_add_shape(&ctx, &s, &o, SF_SHAPE_CAR, test_id) == SF_OK);
    CHECK(sf_flow_samples_write_to_func(&ctx, &s, SF_FFD_BSPLINE, buf_write, &buf) == SF_OK);
    CHECK(sf_flow_shard_load_memory(&ctx, buf.p, buf.len, "shard", &sh) == SF_OK);
    sf_shape_category_cube(SF_SHAPE_CAR, &cube);
    for (i = 0; i < sh.n; i++) {
        const int32_t *inf = sh.info + 7 * (size_t)i;
        sf_mesh in = {0, 0, NULL, NULL, NULL, NULL};
        if (inf[2] != 1 || inf[4] != 1) continue;   /* attribute 1, "more": every level once */
        CHECK(sf_flow_shard_sample(&ctx, &sh, i, a, NULL, NULL) == SF_OK);
        if (inf[5] == SF_FLOW_DATA_MESH) {
            sf_shape_params base, p;
            sf_flow_base_shape(&ctx, 4, SF_SHAPE_CAR, inf[1], &base);
            sf_shape_at_level(&ctx, &base, inf[2], (float)inf[3], &p);
            CHECK(sf_shape_build(&ctx, &p, &in, NULL) == SF_OK);
            CHECK(sf_flow_input_voxels(&ctx, &in, 0, R, &cube, b, NULL) == SF_OK);
            seen_mesh++;
            for (v = 0; v < nv && a[v] == b[v]; v++) {}
            mesh_ok += v == nv;
        } else {
            int64_t e0 = sh.eval_offset[i], e1 = sh.eval_offset[i + 1];
            CHECK(sf_mesh_alloc(&ctx, &in, (int)(e1 - e0), 0, 0, 0) == SF_OK);
            memcpy(in.positions, sh.eval_src + 3 * e0, sizeof(float) * 3 * (size_t)(e1 - e0));
            CHECK(sf_flow_input_voxels(&ctx, &in, 1, R, &cube, b, NULL) == SF_OK);
            seen_points++;
            for (v = 0; v < nv && a[v] == b[v]; v++) {}
            points_ok += v == nv;
        }
        sf_mesh_free(&in);
    }
    CHECK(seen_mesh == 5 && seen_points == 5);
    CHECK(mesh_ok == seen_mesh && points_ok == seen_points);
    sf_flow_shard_free(&sh);
    sf_flow_samples_free(&s);
    free(buf.p); free(a); free(b);
    sf_context_release(&ctx);
}

/* sf_flow_deform with flows known exactly: zero prediction layers leave every vertex where it was
   (bit for bit); a constant output bias c (in voxels) moves every vertex whose stencil lies inside
   the lattice by exactly c voxels a step (both bases sum to one); a NaN bias is an error that leaves the mesh as it
   was; an input outside the cube warns, and so does one that fills it. */
static void test_deform_known_flows(void)
{
    sf_context ctx = ctx0();
    sf_flow_model m;
    sf_flownet_options no;
    sf_shape_params p;
    sf_mesh mesh = {0, 0, NULL, NULL, NULL, NULL}, copy = {0, 0, NULL, NULL, NULL, NULL};
    sf_flow_deform_options o;
    sf_flow_deform_report rep;
    sf_flow_field flows[2];
    sf_flow_layer *out;
    int i, moved_ok = 0, interior = 0;
    memset(&no, 0, sizeof no);
    memset(&o, 0, sizeof o);
    memset(flows, 0, sizeof flows);
    no.zero_output = 1;
    no.he_init = 1;
    CHECK(sf_flow_model_init(&ctx, &m, SF_FLOW_F1_16, SF_SHAPE_CHAIR, SF_FFD_BSPLINE, &no) == SF_OK);
    CHECK(sf_flow_base_shape(&ctx, 2, SF_SHAPE_CHAIR, 1, &p) == SF_OK);
    CHECK(sf_shape_build(&ctx, &p, &mesh, NULL) == SF_OK);
    CHECK(sf_mesh_copy(&ctx, &mesh, &copy) == SF_OK);
    CHECK(sf_flow_intention_parse(&ctx, SF_SHAPE_CHAIR, "comfortable+", o.intention) == SF_OK);
    CHECK(sf_flow_deform(&ctx, &m, &mesh, &o, &rep) == SF_OK);
    CHECK(same_values(mesh.positions, copy.positions, 3 * (size_t)mesh.n_vertices));
    CHECK(rep.warnings == 0 && rep.occupancy > 0.01f && rep.occupancy < 0.5f && rep.max_displacement == 0);
    /* a constant flow of 0.01 along x */
    out = output_layer(&m.net);
    CHECK(out != NULL);
    CHECK(m.flow_unit == 1.0f / 16);   /* the network's flow is in voxels of the 16^3 lattice */
    if (out) out->b->data[0] = 0.01f / m.flow_unit;   /* exact: a power of two */
    o.steps = 2;
    o.flows = flows;
    CHECK(sf_flow_deform(&ctx, &m, &mesh, &o, &rep) == SF_OK);
    for (i = 0; i < mesh.n_vertices; i++) {
        const float *a = copy.positions + 3 * (size_t)i, *b = mesh.positions + 3 * (size_t)i;
        /* a stencil (s - 1 .. s + 2 in lattice units) inside [0, R-1] on every axis, at both steps */
        int k, inside = 1;
        for (k = 0; k < 3; k++) { float s = (a[k] + 0.5f) * 16 - 0.5f; if (s < 1.05f || s > 13.9f) inside = 0; }
        if (!inside) continue;
        interior++;
        /* two float additions of 0.01 to coordinates below 0.5 */
        if (fabsf(b[0] - a[0] - 0.02f) < 1e-6f && b[1] == a[1] && b[2] == a[2]) moved_ok++;
    }
    CHECK(interior > 1000 && moved_ok == interior);
    CHECK(flows[0].res == 16 && flows[1].res == 16 && flows[0].v[0] == 0.01f && flows[1].v[3 * 100] == 0.01f && flows[0].v[1] == 0.0f);
    CHECK_NEAR(rep.max_displacement, 0.02, 1e-6);
    /* NaN: an error, and the input as it was */
    sf_mesh_free(&copy);
    CHECK(sf_mesh_copy(&ctx, &mesh, &copy) == SF_OK);
    if (out) out->b->data[1] = NAN;
    o.steps = 1;
    o.flows = NULL;
    CHECK(sf_flow_deform(&ctx, &m, &mesh, &o, &rep) == SF_ERR_RANGE);
    CHECK(strstr(ctx.message, "not finite") != NULL);
    CHECK(same_values(mesh.positions, copy.positions, 3 * (size_t)mesh.n_vertices));
    if (out) out->b->data[1] = 0.0f;
    /* far outside the cube: nothing seen */
    for (i = 0; i < 3 * mesh.n_vertices; i++) mesh.positions[i] += 5.0f;
    CHECK(sf_flow_deform(&ctx, &m, &mesh, &o, &rep) == SF_OK);
    CHECK((rep.warnings & SF_FLOW_WARN_EMPTY) && (rep.warnings & SF_FLOW_WARN_OUTSIDE) && rep.n_outside == mesh.n_vertices);
    /* filling the cube: a dense point set */
    {
        sf_mesh cloud = {0, 0, NULL, NULL, NULL, NULL};
        sf_rng rng;
        sf_rng_seed(&rng, 3, 0);
        CHECK(sf_mesh_alloc(&ctx, &cloud, 40000, 0, 0, 0) == SF_OK);
        for (i = 0; i < 3 * 40000; i++) cloud.positions[i] = sf_rng_uniform(&rng) - 0.5f;
        CHECK(sf_flow_deform(&ctx, &m, &cloud, &o, &rep) == SF_OK);
        CHECK((rep.warnings & SF_FLOW_WARN_FULL) && !(rep.warnings & SF_FLOW_WARN_EMPTY));
        sf_mesh_free(&cloud);
    }
    /* bad options */
    o.steps = SF_FLOW_MAX_STEPS + 1;
    CHECK(sf_flow_deform(&ctx, &m, &mesh, &o, &rep) == SF_ERR_INVALID);
    o.steps = 1;
    o.intention[0] = 2.0f;
    CHECK(sf_flow_deform(&ctx, &m, &mesh, &o, &rep) == SF_ERR_INVALID);
    sf_flow_field_free(&flows[0]); sf_flow_field_free(&flows[1]);
    sf_mesh_free(&mesh); sf_mesh_free(&copy);
    sf_flow_model_free(&m);
    sf_context_release(&ctx);
}

/* sf_flow_point_loss: its value is the mean squared distance of the points moved by sf_ffd_apply
   with the same lattice from their targets (the evaluation's own FFD), and its gradient matches
   central differences. Two samples on a 4^3 lattice, points inside the cube and near its faces
   (where the stencil reaches ghost vertices, which carry no displacement). */
typedef struct point_loss_case { sf_flow_points pts; } point_loss_case;
static sf_tensor *build_point_loss(sf_tape *t, sf_tensor **in, void *user)
{
    return sf_flow_point_loss(t, in[0], &((point_loss_case *)user)->pts);
}

static void test_flow_point_loss(void)
{
    sf_context ctx = ctx0();
    enum { R = 4, P0 = 7, P1 = 5, P = P0 + P1 };
    int shape[5] = {2, 3, R, R, R}, i, k, c, s;
    int32_t offset[3] = {0, P0, P}, idx[P * 64];
    float w[P * 64], pts[P * 3], target[P * 3], moved[P * 3];
    double want = 0;
    sf_cube cube = {{-0.5f, -0.5f, -0.5f}, {0.5f, 0.5f, 0.5f}};
    sf_flow_field field;
    sf_tensor *flow = sf_tensor_create(&ctx, 5, shape, 1), *in[1];
    sf_rng rng;
    sf_tape t;
    point_loss_case pc;
    sf_gradcheck_options go;
    sf_gradcheck_report rep;
    memset(&field, 0, sizeof field);
    CHECK(flow != NULL && sf_flow_field_alloc(&ctx, &field, R, &cube, SF_FFD_BSPLINE) == SF_OK);
    sf_rng_seed(&rng, 9, 0);
    for (i = 0; i < (int)flow->size; i++) flow->data[i] = sf_rng_uniform(&rng) - 0.5f;
    for (i = 0; i < P; i++)
        for (c = 0; c < 3; c++) {
            pts[3 * i + c] = 0.96f * (sf_rng_uniform(&rng) - 0.5f);   /* up to 0.02 from the faces */
            target[3 * i + c] = 0.2f * (sf_rng_uniform(&rng) - 0.5f);
        }
    for (i = 0; i < P; i++) {
        sf_ffd_weights(&field, pts + 3 * i, idx + 64 * i, w + 64 * i);
        for (k = 0; k < 64; k++) if (idx[64 * i + k] < 0) { idx[64 * i + k] = 0; w[64 * i + k] = 0; }
    }
    /* the brute-force value: each sample's lattice as a flow field, its points moved by FFD */
    for (s = 0; s < 2; s++) {
        sf_flow_field_from_channels(&field, flow->data + (size_t)s * 3 * R * R * R);
        CHECK(sf_ffd_apply(&ctx, &field, pts + 3 * offset[s], offset[s + 1] - offset[s], moved + 3 * offset[s]) == SF_OK);
    }
    for (i = 0; i < P; i++)
        for (c = 0; c < 3; c++) { double d = moved[3 * i + c] - pts[3 * i + c] - target[3 * i + c]; want += d * d; }
    want /= P;
    pc.pts.n_samples = 2; pc.pts.offset = offset; pc.pts.idx = idx; pc.pts.w = w; pc.pts.target = target;
    sf_tape_init(&t, &ctx);
    {
        sf_tensor *y = sf_flow_point_loss(&t, flow, &pc.pts);
        CHECK(y != NULL);
        /* float sums of 64 products against a double reference: relative 1e-5 is float rounding */
        if (y) CHECK(fabs(y->data[0] - want) <= 1e-5 * want + 1e-7);
    }
    sf_tape_release(&t);
    in[0] = flow;
    memset(&go, 0, sizeof go);
    go.max_per_input = 384;   /* every element: 2 x 3 x 64 */
    CHECK(sf_gradcheck(&ctx, build_point_loss, &pc, in, 1, &go, &rep) == SF_OK);
    CHECK(rep.failed == 0 && rep.checked == 384);
    /* a lattice of the wrong batch size is refused */
    offset[2] = P; pc.pts.n_samples = 1;
    sf_tape_init(&t, &ctx);
    CHECK(sf_flow_point_loss(&t, flow, &pc.pts) == NULL && ctx.result == SF_ERR_SHAPE);
    sf_tape_release(&t);
    sf_flow_field_free(&field);
    sf_tensor_destroy(flow);
    sf_context_release(&ctx);
}

int main(void)
{
    RUN(test_bvh_nearest);
    RUN(test_knn_against_brute_force);
    RUN(test_intentions);
    RUN(test_model_file);
    RUN(test_deform_sees_the_dataset_voxels);
    RUN(test_deform_known_flows);
    RUN(test_flow_point_loss);
    TEST_MAIN_END();
}
