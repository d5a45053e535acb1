/* The procedural shapes and the flow dataset: fixed topology, closed parts, determinism, step
   sizes, what each attribute moves, exact scan targets, splits, the exact grid motion, corruption
   percentages, shard round trips and corrupt shards, and fitted flows against their residuals. */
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

/* a base shape of a given variant: draw until the sampler picks it */
static void shape_of_variant(sf_context *ctx, int category, int variant, uint64_t seed, sf_shape_params *p)
{
    sf_rng rng;
    sf_rng_seed(&rng, seed, (uint64_t)category);
    do sf_shape_sample(ctx, category, &rng, p); while (p->variant != variant);
}

/* bounding box of the vertices of part `name` (the first part of that name) */
static int part_bounds(const sf_mesh *m, const sf_shape_parts *parts, const char *name, float lo[3], float hi[3])
{
    int p, v, k;
    for (p = 0; p < parts->n_parts; p++) {
        if (strcmp(parts->name[p], name) != 0) continue;
        for (k = 0; k < 3; k++) { lo[k] = 1e30f; hi[k] = -1e30f; }
        for (v = parts->first_vertex[p]; v < parts->first_vertex[p + 1]; v++)
            for (k = 0; k < 3; k++) {
                float x = m->positions[3 * v + k];
                if (x < lo[k]) lo[k] = x;
                if (x > hi[k]) hi[k] = x;
            }
        return 1;
    }
    return 0;
}

/* Every (category, variant): the same vertex count and the very same faces for other parameters
   and at every level of every attribute; 5k to 40k triangles; every part closed (each edge in
   exactly two of the part's faces) with a positive volume (faces point outward). */
static void test_topology_and_closed_parts(void)
{
    sf_context ctx = ctx0();
    int c, v, a, l;
    for (c = 0; c < SF_SHAPE_CATEGORY_COUNT; c++)
        for (v = 0; v < SF_SHAPE_VARIANTS; v++) {
            sf_shape_params p0, p1, q;
            sf_mesh m0 = {0, 0, NULL, NULL, NULL, NULL}, m1 = {0, 0, NULL, NULL, NULL, NULL};
            sf_shape_parts parts, parts1;
            int p;
            shape_of_variant(&ctx, c, v, 3, &p0);
            shape_of_variant(&ctx, c, v, 99, &p1);
            CHECK(sf_shape_build(&ctx, &p0, &m0, &parts) == SF_OK);
            CHECK(m0.n_faces >= 5000 && m0.n_faces <= 40000);
            CHECK(parts.n_parts >= 4 && parts.first_face[parts.n_parts] == m0.n_faces && parts.first_vertex[parts.n_parts] == m0.n_vertices);
            for (a = 0; a < SF_FLOW_ATTRIBUTES; a++)
                for (l = 0; l < SF_FLOW_LEVELS; l += 5) {
                    CHECK(sf_shape_at_level(&ctx, &p1, a, (float)l, &q) == SF_OK);
                    CHECK(sf_shape_build(&ctx, &q, &m1, &parts1) == SF_OK);
                    CHECK(m1.n_vertices == m0.n_vertices && m1.n_faces == m0.n_faces);
                    if (m1.n_faces == m0.n_faces) CHECK(memcmp(m0.faces, m1.faces, sizeof(int32_t) * 3 * (size_t)m0.n_faces) == 0);
                    CHECK(memcmp(&parts, &parts1, sizeof parts) == 0);
                }
            for (p = 0; p < parts.n_parts; p++) {
                sf_mesh part;
                sf_mesh_edges e;
                double vol = 0;
                int f, k, bad = 0;
                memset(&part, 0, sizeof part);
                part.n_vertices = m0.n_vertices;
                part.positions = m0.positions;
                part.n_faces = parts.first_face[p + 1] - parts.first_face[p];
                part.faces = m0.faces + 3 * (size_t)parts.first_face[p];
                CHECK(sf_mesh_edges_build(&ctx, &part, &e) == SF_OK);
                for (k = 0; k < e.n_edges; k++) bad += e.face_count[k] != 2;
                CHECK(bad == 0);
                sf_mesh_edges_free(&e);
                for (f = 0; f < part.n_faces; f++) {     /* divergence theorem: sum of a . (b x c) / 6 */
                    const float *A = m0.positions + 3 * part.faces[3 * f], *B = m0.positions + 3 * part.faces[3 * f + 1], *C = m0.positions + 3 * part.faces[3 * f + 2];
                    vol += (A[0] * ((double)B[1] * C[2] - (double)B[2] * C[1]) - A[1] * ((double)B[0] * C[2] - (double)B[2] * C[0]) +
                            A[2] * ((double)B[0] * C[1] - (double)B[1] * C[0])) / 6;
                }
                if (!(vol > 0)) printf("  %s %s part %s has volume %g\n", sf_shape_category_name(c), sf_shape_variant_name(c, v), parts.name[p], vol);
                CHECK(vol > 0);
            }
            sf_mesh_free(&m0);
            sf_mesh_free(&m1);
        }
    sf_context_release(&ctx);
}

/* The same seed gives the same bits; another seed another shape. */
static void test_determinism(void)
{
    sf_context ctx = ctx0();
    sf_shape_params a, b, c;
    sf_mesh ma = {0, 0, NULL, NULL, NULL, NULL}, mb = {0, 0, NULL, NULL, NULL, NULL};
    CHECK(sf_flow_base_shape(&ctx, 7, SF_SHAPE_AIRPLANE, 12, &a) == SF_OK);
    CHECK(sf_flow_base_shape(&ctx, 7, SF_SHAPE_AIRPLANE, 12, &b) == SF_OK);
    CHECK(sf_flow_base_shape(&ctx, 8, SF_SHAPE_AIRPLANE, 12, &c) == SF_OK);
    CHECK(memcmp(&a, &b, sizeof a) == 0);
    CHECK(memcmp(a.value, c.value, sizeof a.value) != 0);
    CHECK(sf_shape_build(&ctx, &a, &ma, NULL) == SF_OK && sf_shape_build(&ctx, &b, &mb, NULL) == SF_OK);
    CHECK(ma.n_vertices == mb.n_vertices && memcmp(ma.positions, mb.positions, sizeof(float) * 3 * (size_t)ma.n_vertices) == 0);
    sf_mesh_free(&ma);
    sf_mesh_free(&mb);
    sf_context_release(&ctx);
}

/* Each attribute's mean step (over the surface, exact correspondence by face and barycentric
   coordinates) is between 2% and 12% of the cube edge, as the issue asks, and no deformed point
   leaves the cube. 8 shapes a category: the means vary by about 0.05 points between draws. */
static void test_step_sizes(void)
{
    sf_context ctx = ctx0();
    enum { NS = 8, NP = 1000 };
    static sf_surface_sample smp[NP];
    static int32_t face[NP];
    static float bary[3 * NP], q[3 * NP];
    int c, a, i, s, k;
    for (c = 0; c < SF_SHAPE_CATEGORY_COUNT; c++)
        for (a = 0; a < SF_FLOW_ATTRIBUTES; a++) {
            double sum = 0;
            long outside = 0;
            sf_rng rng;
            sf_rng_seed(&rng, 5, (uint64_t)(c * 10 + a));
            for (i = 0; i < NS; i++) {
                sf_shape_params b, p0, p1;
                sf_mesh m0 = {0, 0, NULL, NULL, NULL, NULL}, m1 = {0, 0, NULL, NULL, NULL, NULL};
                sf_flow_base_shape(&ctx, 5, c, i, &b);
                for (s = 0; s + 1 < SF_FLOW_LEVELS; s++) {
                    sf_shape_at_level(&ctx, &b, a, (float)s, &p0);
                    sf_shape_at_level(&ctx, &b, a, (float)s + 1, &p1);
                    sf_shape_build(&ctx, &p0, &m0, NULL);
                    sf_shape_build(&ctx, &p1, &m1, NULL);
                    sf_mesh_sample_surface(&ctx, &m0, NP, &rng, smp);
                    for (k = 0; k < NP; k++) { face[k] = smp[k].face; memcpy(bary + 3 * k, smp[k].bary, sizeof smp[k].bary); }
                    sf_mesh_points_at(&ctx, &m1, face, bary, NP, q);
                    for (k = 0; k < NP; k++) {
                        double dx = q[3 * k] - smp[k].point[0], dy = q[3 * k + 1] - smp[k].point[1], dz = q[3 * k + 2] - smp[k].point[2];
                        sum += sqrt(dx * dx + dy * dy + dz * dz);
                        outside += fabsf(q[3 * k]) > 0.5f || fabsf(q[3 * k + 1]) > 0.5f || fabsf(q[3 * k + 2]) > 0.5f;
                    }
                }
                sf_mesh_free(&m0);
                sf_mesh_free(&m1);
            }
            sum /= (double)NS * (SF_FLOW_LEVELS - 1) * NP;
            printf("  %-8s %-12s mean step %.2f%% of the cube edge, %ld points outside\n", sf_shape_category_name(c),
                   sf_shape_attribute_name(c, a), 100 * sum, outside);
            CHECK(sum >= 0.02 && sum <= 0.12);
            CHECK(outside == 0);
        }
    sf_context_release(&ctx);
}

/* Level 5 minus level 0 is the table's delta, and the geometry moves the way the word says. */
static void test_attributes_move_what_they_say(void)
{
    sf_context ctx = ctx0();
    sf_shape_params b, lo, hi;
    sf_mesh m = {0, 0, NULL, NULL, NULL, NULL};
    sf_shape_parts parts;
    float l0[3], h0[3], l5[3], h5[3];
    int c, a, j;
    for (c = 0; c < SF_SHAPE_CATEGORY_COUNT; c++)
        for (a = 0; a < SF_FLOW_ATTRIBUTES; a++) {
            sf_flow_base_shape(&ctx, 1, c, 3, &b);
            sf_shape_at_level(&ctx, &b, a, 0, &lo);
            sf_shape_at_level(&ctx, &b, a, 5, &hi);
            for (j = 0; j < sf_shape_n_params(c); j++)   /* float rounding of base +- delta / 2 */
                CHECK_NEAR(hi.value[j] - lo.value[j], sf_shape_attribute_delta(c, a, j), 1e-5 * (1 + fabs(b.value[j])));
        }
    CHECK(sf_shape_at_level(&ctx, &b, 5, 1, &lo) != SF_OK);            /* no attribute 5 */
    CHECK(sf_shape_at_level(&ctx, &b, 0, 5.5f, &lo) != SF_OK);         /* no level 5.5 */
#define EXTENTS(cat, attr, part)                                                             \
    do {                                                                                     \
        sf_flow_base_shape(&ctx, 1, cat, 4, &b);                                             \
        sf_shape_at_level(&ctx, &b, attr, 0, &lo);                                           \
        sf_shape_build(&ctx, &lo, &m, &parts);                                               \
        CHECK(part_bounds(&m, &parts, part, l0, h0));                                        \
        sf_shape_at_level(&ctx, &b, attr, 5, &hi);                                           \
        sf_shape_build(&ctx, &hi, &m, &parts);                                               \
        CHECK(part_bounds(&m, &parts, part, l5, h5));                                        \
    } while (0)
    EXTENTS(SF_SHAPE_CAR, 1, "cabin");       /* sporty lowers the roof */
    CHECK(h5[1] < h0[1] - 0.02f);
    EXTENTS(SF_SHAPE_CAR, 2, "body");        /* compact shortens the body */
    CHECK(h5[0] - l5[0] < h0[0] - l0[0] - 0.1f);
    EXTENTS(SF_SHAPE_CAR, 3, "body");        /* muscular widens it */
    CHECK(h5[2] - l5[2] > h0[2] - l0[2] + 0.05f);
    EXTENTS(SF_SHAPE_SHOE, 3, "heel");       /* feminine raises the heel */
    CHECK(h5[1] - l5[1] > h0[1] - l0[1] + 0.03f);
    EXTENTS(SF_SHAPE_CHAIR, 1, "back");      /* ergonomic: a taller back */
    CHECK(h5[1] > h0[1] + 0.05f);
    EXTENTS(SF_SHAPE_CHAIR, 0, "seat");      /* comfortable: a wider seat */
    CHECK(h5[2] - l5[2] > h0[2] - l0[2] + 0.05f);
    EXTENTS(SF_SHAPE_AIRPLANE, 4, "wing");   /* civilian: a longer span */
    CHECK(fmaxf(fabsf(l5[2]), fabsf(h5[2])) > fmaxf(fabsf(l0[2]), fabsf(h0[2])) + 0.05f);
    EXTENTS(SF_SHAPE_AIRPLANE, 2, "fuselage");   /* stealth flattens the fuselage */
    CHECK((h5[1] - l5[1]) / (h5[2] - l5[2]) < 0.8f * (h0[1] - l0[1]) / (h0[2] - l0[2]));
#undef EXTENTS
    sf_mesh_free(&m);
    sf_context_release(&ctx);
}

/* The split is by whole shapes: each id in one split, 20% test and 10% of the rest validation,
   stable for a seed; samples of two splits never join one shard. */
static void test_splits(void)
{
    sf_context ctx = ctx0();
    int sizes[3] = {10, 100, 400}, k, i;
    for (k = 0; k < 3; k++) {
        int n = sizes[k], count[3] = {0, 0, 0}, same = 0, n_test = (n + 2) / 5, n_val = (n - n_test + 5) / 10;
        for (i = 0; i < n; i++) {
            int s = sf_flow_split_of(9, SF_SHAPE_CAR, n, i);
            CHECK(s >= 0 && s <= 2);
            if (s >= 0 && s <= 2) count[s]++;
            same += s == sf_flow_split_of(10, SF_SHAPE_CAR, n, i);
        }
        CHECK(count[SF_FLOW_SPLIT_TEST] == n_test && count[SF_FLOW_SPLIT_VAL] == n_val && count[SF_FLOW_SPLIT_TRAIN] == n - n_test - n_val);
        {
            /* all at once: the very same splits */
            int32_t *all = (int32_t *)malloc(sizeof(int32_t) * (size_t)n);
            int differ = 0;
            CHECK(sf_flow_splits(&ctx, 9, SF_SHAPE_CAR, n, all) == SF_OK);
            for (i = 0; i < n; i++) differ += all[i] != sf_flow_split_of(9, SF_SHAPE_CAR, n, i);
            CHECK(differ == 0);
            free(all);
        }
        if (n >= 100) CHECK(same < n);     /* another seed, another split */
    }
    CHECK(sf_flow_split_of(1, 0, 10, 10) == -1);
    {
        sf_flow_samples s;
        sf_flow_data_options o;
        int test_id = -1, train_id = -1;
        memset(&s, 0, sizeof s);
        memset(&o, 0, sizeof o);
        o.res = 8; o.types = 1 << SF_FLOW_DATA_MESH; o.n_shapes = 10; o.seed = 2; o.n_points = 64; o.n_fit_points = 256;
        for (i = 0; i < 10; i++) {
            int sp = sf_flow_split_of(2, SF_SHAPE_CHAIR, 10, i);
            if (sp == SF_FLOW_SPLIT_TEST && test_id < 0) test_id = i;
            if (sp == SF_FLOW_SPLIT_TRAIN && train_id < 0) train_id = i;
        }
        CHECK(sf_flow_samples_add_shape(&ctx, &s, &o, SF_SHAPE_CHAIR, test_id) == SF_OK);
        CHECK(s.split == SF_FLOW_SPLIT_TEST && s.n == 50);
        for (i = 0; i < s.n; i++) CHECK(s.info[7 * i + 1] == test_id && s.info[7 * i + 6] == SF_FLOW_AUG_NONE);
        CHECK(sf_flow_samples_add_shape(&ctx, &s, &o, SF_SHAPE_CHAIR, train_id) != SF_OK);
        CHECK(strstr(ctx.message, "does not join") != NULL);
        sf_flow_samples_free(&s);
    }
    sf_context_release(&ctx);
}

/* A quarter turn about +y and a whole-voxel shift of a flow deform turned and shifted points
   exactly as the turned and shifted deformation of the points: p -> M p + t commutes with the
   FFD. Both bases, random flows whose support keeps off the border. */
static void test_grid_move_is_exact(void)
{
    sf_context ctx = ctx0();
    sf_cube cube;
    int basis, turns;
    sf_shape_category_cube(0, &cube);
    for (basis = 0; basis < 2; basis++)
        for (turns = 0; turns < 4; turns++) {
            enum { R = 12, NP = 500 };
            sf_flow_field f, g;
            static float p[3 * NP], q[3 * NP], pm[3 * NP], qm[3 * NP];
            int shift[3] = {1, -2, 2}, a, b, c, i;
            float h = (cube.hi[0] - cube.lo[0]) / R;
            double worst = 0;
            sf_rng rng;
            sf_rng_seed(&rng, 11, (uint64_t)(basis * 4 + turns));
            sf_flow_field_alloc(&ctx, &f, R, &cube, (sf_ffd_basis)basis);
            sf_flow_field_alloc(&ctx, &g, R, &cube, (sf_ffd_basis)basis);
            for (a = 3; a < R - 3; a++) for (b = 3; b < R - 3; b++) for (c = 3; c < R - 3; c++)
                for (i = 0; i < 3; i++) f.v[3 * ((a * R + b) * R + c) + i] = 0.02f * (sf_rng_uniform(&rng) - 0.5f);
            sf_grid_move(R, 3, f.v, turns, shift, g.v);
            for (i = 0; i < NP; i++) {                   /* points in the middle of the cube */
                float x = 0.5f * (sf_rng_uniform(&rng) - 0.5f), y = 0.5f * (sf_rng_uniform(&rng) - 0.5f), z = 0.5f * (sf_rng_uniform(&rng) - 0.5f);
                int t;
                p[3 * i] = x; p[3 * i + 1] = y; p[3 * i + 2] = z;
                for (t = 0; t < turns; t++) { float nx = z, nz = -x; x = nx; z = nz; }   /* (x, z) -> (z, -x) about the center 0 */
                pm[3 * i] = x + shift[0] * h; pm[3 * i + 1] = y + shift[1] * h; pm[3 * i + 2] = z + shift[2] * h;
            }
            sf_ffd_apply(&ctx, &f, p, NP, q);
            sf_ffd_apply(&ctx, &g, pm, NP, qm);
            for (i = 0; i < NP; i++) {
                float x = q[3 * i], y = q[3 * i + 1], z = q[3 * i + 2];
                int t, k;
                for (t = 0; t < turns; t++) { float nx = z, nz = -x; x = nx; z = nz; }
                x += shift[0] * h; y += shift[1] * h; z += shift[2] * h;
                for (k = 0; k < 3; k++) {
                    double d = fabs((k == 0 ? x : k == 1 ? y : z) - qm[3 * i + k]);
                    if (d > worst) worst = d;
                }
            }
            /* float rounding of point coordinates near 0.25 (the Bernstein basis is symmetric
               too, but its stencil jumps at the lattice planes: points on them are measure zero) */
            CHECK(worst < 2e-6);
            sf_flow_field_free(&f);
            sf_flow_field_free(&g);
        }
    sf_context_release(&ctx);
}

/* Noise and missing parts land on the requested percentage of filled voxels within one point,
   recounted here from the grids. */
static void test_corruptions(void)
{
    sf_context ctx = ctx0();
    sf_shape_params b;
    sf_mesh m = {0, 0, NULL, NULL, NULL, NULL};
    sf_voxelize_options vo;
    sf_voxel_grid g0, g;
    sf_cube cube;
    float pct[4] = {5, 10, 20, 40}, got;
    static sf_surface_sample smp[2048];
    static float pts[3 * 2048];
    static int32_t face[2048];
    sf_rng rng;
    int i, k;
    sf_flow_base_shape(&ctx, 1, SF_SHAPE_CHAIR, 0, &b);
    sf_shape_build(&ctx, &b, &m, NULL);
    sf_shape_category_cube(SF_SHAPE_CHAIR, &cube);
    memset(&vo, 0, sizeof vo);
    vo.res = 32; vo.use_cube = 1; vo.cube = cube;
    memset(&g0, 0, sizeof g0);
    CHECK(sf_voxelize_mesh(&ctx, &m, &vo, &g0) == SF_OK);
    sf_rng_seed(&rng, 4, 0);
    sf_mesh_sample_surface(&ctx, &m, 2048, &rng, smp);
    for (i = 0; i < 2048; i++) { memcpy(pts + 3 * i, smp[i].point, sizeof smp[i].point); face[i] = smp[i].face; }
    for (k = 0; k < 4; k++) {
        size_t n0 = sf_voxel_count(&g0), n1;
        double real;
        memset(&g, 0, sizeof g);
        CHECK(sf_voxel_grid_alloc(&ctx, &g, 32, &cube) == SF_OK);
        memcpy(g.occ, g0.occ, 32 * 32 * 32);
        CHECK(sf_corrupt_noise(&ctx, &g, pts, 2048, pct[k], &rng, &got) == SF_OK);
        n1 = sf_voxel_count(&g);
        real = 100.0 * ((double)n1 - (double)n0) / (double)n0;
        printf("  noise %g%%: %.2f%% extra voxels\n", (double)pct[k], real);
        CHECK(fabs(real - pct[k]) <= 1 && fabs(real - got) < 1e-3);
        for (i = 0; i < 32 * 32 * 32; i++) if (g0.occ[i] && !g.occ[i]) break;
        CHECK(i == 32 * 32 * 32);                            /* noise only adds */
        sf_voxel_grid_free(&g);
        /* missing parts, on the mesh and on a point set */
        CHECK(sf_corrupt_missing(&ctx, &m, NULL, NULL, 0, 32, &cube, pct[k], &rng, &g, &got) == SF_OK);
        real = 100.0 * ((double)n0 - (double)sf_voxel_count(&g)) / (double)n0;
        printf("  missing %g%% (mesh): %.2f%% voxels gone\n", (double)pct[k], real);
        CHECK(fabs(real - pct[k]) <= 1 && fabs(real - got) < 1e-3);
        sf_voxel_grid_free(&g);
        {
            sf_voxel_grid gp;
            size_t np0;
            memset(&gp, 0, sizeof gp);
            sf_voxelize_points(&ctx, pts, 2048, &vo, &gp, NULL);
            np0 = sf_voxel_count(&gp);
            sf_voxel_grid_free(&gp);
            CHECK(sf_corrupt_missing(&ctx, &m, pts, face, 2048, 32, &cube, pct[k], &rng, &g, &got) == SF_OK);
            real = 100.0 * ((double)np0 - (double)sf_voxel_count(&g)) / (double)np0;
            printf("  missing %g%% (points): %.2f%% voxels gone\n", (double)pct[k], real);
            CHECK(fabs(real - pct[k]) <= 1);
            sf_voxel_grid_free(&g);
        }
    }
    CHECK(sf_corrupt_noise(&ctx, &g0, pts, 2048, -1, &rng, &got) != SF_OK);
    CHECK(sf_corrupt_missing(&ctx, &m, pts, NULL, 2048, 32, &cube, 10, &rng, &g, &got) != SF_OK);
    sf_voxel_grid_free(&g0);
    sf_mesh_free(&m);
    sf_context_release(&ctx);
}

static int buf_write(void *user, const void *data, size_t size) { return sft_buf_write(user, data, size); }

/* One shape of every type, with augmentation: the scan's points lie on the source mesh and their
   targets on the target mesh (brute force over all faces); the fitted flow reproduces the targets
   to within the stored residual, which stays well under the step; a moved sample reads back as
   the moved input and the moved flow; a shard round-trips bit for bit through memory, and corrupt
   or truncated shards are refused. */
static void test_samples_and_shards(void)
{
    sf_context ctx = ctx0();
    sf_flow_samples s;
    sf_flow_data_options o;
    sf_flow_shard sh;
    sft_buf buf;
    int train_id = -1, i, n_checked = 0, n_moved = 0, n_part = 0, n_jitter = 0;
    const int R = 16;
    size_t nv = (size_t)R * R * R;
    float *vox = (float *)malloc(nv * sizeof(float)), *flow = (float *)malloc(3 * nv * sizeof(float)), *vox0 = (float *)malloc(nv * sizeof(float));
    float *flow0 = (float *)malloc(3 * nv * sizeof(float)), *tmp = (float *)malloc(3 * nv * sizeof(float)), it[5];
    double floor_sum = 0, step_sum = 0;
    memset(&s, 0, sizeof s);
    memset(&o, 0, sizeof o);
    memset(&buf, 0, sizeof buf);
    o.res = R; o.augment = 3; o.n_shapes = 10; o.seed = 3; o.n_points = 400; o.n_train_eval = 100; o.n_fit_points = 1024;
    for (i = 0; i < 10 && train_id < 0; i++) if (sf_flow_split_of(3, SF_SHAPE_SHOE, 10, i) == SF_FLOW_SPLIT_TRAIN) train_id = i;
    CHECK(sf_flow_samples_add_shape(&ctx, &s, &o, SF_SHAPE_SHOE, train_id) == SF_OK);
    CHECK(s.n == 50 * 3 * (1 + 3) && s.n_flows == 50);
    /* exact scan targets: the first scan sample of attribute 0, step 0 -> 1 */
    {
        sf_shape_params b, p0, p1;
        sf_mesh m0 = {0, 0, NULL, NULL, NULL, NULL}, m1 = {0, 0, NULL, NULL, NULL, NULL};
        sf_flow_base_shape(&ctx, 3, SF_SHAPE_SHOE, train_id, &b);
        sf_shape_at_level(&ctx, &b, 0, 0, &p0);
        sf_shape_at_level(&ctx, &b, 0, 1, &p1);
        sf_shape_build(&ctx, &p0, &m0, NULL);
        sf_shape_build(&ctx, &p1, &m1, NULL);
        for (i = 0; i < s.n; i++) {
            const int32_t *inf = s.info + 7 * i;
            if (inf[2] == 0 && inf[3] == 0 && inf[4] == 1 && inf[5] == SF_FLOW_DATA_SCAN && inf[6] == SF_FLOW_AUG_NONE) {
                int64_t e;
                double worst_src = 0, worst_dst = 0;
                for (e = s.eval_offset[i]; e < s.eval_offset[i + 1] && e < s.eval_offset[i] + 40; e++) {
                    double ds = mesh_distance(&m0, s.eval_src + 3 * e), dd = mesh_distance(&m1, s.eval_dst + 3 * e);
                    if (ds > worst_src) worst_src = ds;
                    if (dd > worst_dst) worst_dst = dd;
                    n_checked++;
                }
                /* float rounding of barycentric combinations of coordinates below 0.5 */
                CHECK(worst_src < 1e-6 && worst_dst < 1e-6);
                break;
            }
        }
        CHECK(n_checked == 40);
        sf_mesh_free(&m0);
        sf_mesh_free(&m1);
    }
    for (i = 0; i < s.n_flows; i++) { floor_sum += s.fit_rms[i]; step_sum += s.step_mean[i]; }
    printf("  shoe at %d^3: fit rms %.4f against a mean step of %.4f (cube edges)\n", R, floor_sum / s.n_flows, step_sum / s.n_flows);
    CHECK(floor_sum < 0.3 * step_sum);          /* the target leaves most of each step to learn */
    {
        /* and on fresh points (the eval points are drawn apart from the fit's): the held-out floor */
        double held = 0;
        int n_held = 0;
        for (i = 0; i < s.n; i++) if (s.eval_residual[i] >= 0) { held += s.eval_residual[i]; n_held++; }
        held /= n_held > 0 ? n_held : 1;
        printf("  held-out fit error %.4f (%d samples)\n", held, n_held);
        CHECK(n_held == 150 && held < 0.25 * step_sum / s.n_flows);
    }
    /* the shard through memory */
    CHECK(sf_flow_samples_write_to_func(&ctx, &s, SF_FFD_BSPLINE, buf_write, &buf) == SF_OK);
    CHECK(sf_flow_shard_load_memory(&ctx, buf.p, buf.len, "mem", &sh) == SF_OK);
    CHECK(sh.n == s.n && sh.n_flows == s.n_flows && sh.n_eval == s.n_eval && sh.res == R && sh.category == SF_SHAPE_SHOE && sh.split == SF_FLOW_SPLIT_TRAIN);
    CHECK(memcmp(sh.info, s.info, sizeof(int32_t) * 7 * (size_t)s.n) == 0);
    CHECK(memcmp(sh.flow_values, s.flow_values, sizeof(uint16_t) * 3 * s.n_values) == 0);
    CHECK(memcmp(sh.eval_dst, s.eval_dst, sizeof(float) * 3 * s.n_eval) == 0);
    {
        sf_flow_field f;
        sf_cube cube;
        double worst = 0;
        sf_shape_category_cube(SF_SHAPE_SHOE, &cube);
        sf_flow_field_alloc(&ctx, &f, R, &cube, SF_FFD_BSPLINE);
        for (i = 0; i < sh.n; i++) {
            int64_t e0 = sh.eval_offset[i], e1 = sh.eval_offset[i + 1], k;
            const int32_t *inf = sh.info + 7 * i, *tr = sh.transform + 4 * i;
            CHECK(sf_flow_shard_sample(&ctx, &sh, i, vox, it, flow) == SF_OK);
            CHECK(it[inf[2]] == (inf[4] > 0 ? 1.0f : 0.0f));
            n_moved += inf[6] == SF_FLOW_AUG_MOVED; n_part += inf[6] == SF_FLOW_AUG_PART_REMOVED; n_jitter += inf[6] == SF_FLOW_AUG_JITTER;
            if (inf[6] == SF_FLOW_AUG_MOVED) {
                /* the unmoved sample of the same pair and type comes first: read it, move it */
                int j;
                for (j = i - 1; j >= 0; j--) if (sh.flow_index[j] == sh.flow_index[i] && sh.info[7 * j + 5] == inf[5] && sh.info[7 * j + 6] == SF_FLOW_AUG_NONE) break;
                CHECK(j >= 0);
                if (j >= 0) {
                    size_t v;
                    sf_flow_shard_sample(&ctx, &sh, j, vox0, NULL, flow0);
                    sf_grid_move(R, 1, vox0, tr[0], tr + 1, tmp);
                    CHECK(memcmp(tmp, vox, nv * sizeof(float)) == 0);
                    for (v = 0; v < nv; v++) { int c; for (c = 0; c < 3; c++) tmp[3 * v + c] = flow0[c * nv + v]; }
                    sf_grid_move(R, 3, tmp, tr[0], tr + 1, flow0);
                    for (v = 0; v < nv; v++) { int c; for (c = 0; c < 3; c++) CHECK(flow[c * nv + v] == flow0[3 * v + c]); }
                }
            }
            if (e1 > e0) {
                float q[3 * 400];
                double sum = 0;
                CHECK(e1 - e0 <= 400);
                sf_flow_field_from_channels(&f, flow);
                sf_ffd_apply(&ctx, &f, sh.eval_src + 3 * e0, (int)(e1 - e0), q);
                for (k = 0; k < e1 - e0; k++) {
                    double dx = q[3 * k] - sh.eval_dst[3 * (e0 + k)], dy = q[3 * k + 1] - sh.eval_dst[3 * (e0 + k) + 1], dz = q[3 * k + 2] - sh.eval_dst[3 * (e0 + k) + 2];
                    sum += sqrt(dx * dx + dy * dy + dz * dz);
                }
                sum /= (double)(e1 - e0);
                /* the stored residual is of the float32 fit; the shard's flow is float16 (relative
                   error 2^-11 of displacements below 0.1, so below 5e-5 per point) */
                if (fabs(sum - sh.eval_residual[i]) > worst) worst = fabs(sum - sh.eval_residual[i]);
            }
        }
        printf("  %d moved, %d part removed, %d jittered; worst |residual - stored| %.2e\n", n_moved, n_part, n_jitter, worst);
        CHECK(worst < 5e-5);
        CHECK(n_moved > 0 && n_part > 0 && n_jitter > 0);
        sf_flow_field_free(&f);
    }
    sf_flow_shard_free(&sh);
    /* corrupt shards: every truncation on a coarse grid, and wrong indices */
    {
        size_t cut, refused = 0, tried = 0;
        for (cut = 0; cut < buf.len; cut += buf.len / 97 + 1) {
            tried++;
            if (sf_flow_shard_load_memory(&ctx, buf.p, cut, "cut", &sh) != SF_OK) refused++;
            else sf_flow_shard_free(&sh);
        }
        CHECK(refused == tried);
        {
            const sf_st_tensor *t;
            sf_safetensors st;
            unsigned char *copy = (unsigned char *)malloc(buf.len);
            int32_t bad = 1 << 20;
            memcpy(copy, buf.p, buf.len);
            CHECK(sf_safetensors_parse(&ctx, copy, buf.len, &st) == SF_OK);
            t = sf_safetensors_find(&st, "flow_index");
            memcpy((unsigned char *)copy + (t->data - copy), &bad, 4);
            CHECK(sf_flow_shard_load_memory(&ctx, copy, buf.len, "bad", &sh) != SF_OK);
            CHECK(strstr(ctx.message, "refers to flow") != NULL);
            memcpy(copy, buf.p, buf.len);
            t = sf_safetensors_find(&st, "flow_mask");
            copy[t->data - copy] ^= 0x10;          /* one bit more or less than value rows */
            CHECK(sf_flow_shard_load_memory(&ctx, copy, buf.len, "bad", &sh) != SF_OK);
            CHECK(strstr(ctx.message, "mask bits") != NULL);
            memcpy(copy, buf.p, buf.len);
            t = sf_safetensors_find(&st, "transform");
            bad = 7;
            memcpy((unsigned char *)copy + (t->data - copy), &bad, 4);
            CHECK(sf_flow_shard_load_memory(&ctx, copy, buf.len, "bad", &sh) != SF_OK);
            sf_safetensors_free(&st);
            free(copy);
        }
    }
    free(buf.p);
    sf_flow_samples_free(&s);
    free(vox); free(flow); free(vox0); free(flow0); free(tmp);
    sf_context_release(&ctx);
}

/* float16 conversion: exact for representable values, round to nearest even, overflow to inf */
static void test_half(void)
{
    unsigned h;
    int bad = 0;
    for (h = 0; h < 65536; h++) {
        float f = sf__half_to_float(h);
        if (f == f && sf__float_to_half(f) != h && !(f == 0 && (h & 0x7FFF) == 0)) bad++;
    }
    CHECK(bad == 0);
    CHECK(sf__float_to_half(1.0f + 1.0f / 4096) == 0x3C00);          /* a tie below: to even */
    CHECK(sf__float_to_half(1.0f + 6.0f / 4096) == 0x3C02);          /* a tie above: to even */
    CHECK(sf__float_to_half(1e6f) == 0x7C00 && sf__float_to_half(-1e6f) == 0xFC00);
    CHECK(sf__float_to_half(1e-9f) == 0);
}

int main(void)
{
    RUN(test_half);
    RUN(test_topology_and_closed_parts);
    RUN(test_determinism);
    RUN(test_attributes_move_what_they_say);
    RUN(test_step_sizes);
    RUN(test_splits);
    RUN(test_grid_move_is_exact);
    RUN(test_corruptions);
    RUN(test_samples_and_shards);
    TEST_MAIN_END();
}
