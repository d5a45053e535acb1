/* Voxels: the shape cube, mesh voxelization against an independent clipping test, solid fill,
   point sets, binvox, and marching cubes (closed, oriented, sphere area and volume). */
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

static void test_shape_cube(void)
{
    sf_context ctx = {0};
    float p[6] = {0, 0, 0, 2, 1, 0.5f}, bad[6] = {0, 0, 0, NAN, 1, 1}, same[6] = {1, 2, 3, 1, 2, 3};
    sf_cube c;
    CHECK(sf_shape_cube(&ctx, p, 2, 0, &c) == SF_OK);
    /* side 2 x 1.1 around the center (1, 0.5, 0.25) */
    CHECK_NEAR(c.lo[0], 1 - 1.1, 1e-6); CHECK_NEAR(c.hi[0], 1 + 1.1, 1e-6);
    CHECK_NEAR(c.lo[1], 0.5 - 1.1, 1e-6); CHECK_NEAR(c.hi[2], 0.25 + 1.1, 1e-6);
    CHECK(sf_shape_cube(&ctx, p, 2, -1, &c) == SF_OK);
    CHECK_NEAR(c.lo[0], 0, 0); CHECK_NEAR(c.hi[0], 2, 0); CHECK_NEAR(c.hi[1] - c.lo[1], 2, 1e-6);
    CHECK(sf_shape_cube(&ctx, p, 2, 0.25f, &c) == SF_OK);
    CHECK_NEAR(c.hi[0] - c.lo[0], 3, 1e-6);
    CHECK(sf_shape_cube(&ctx, bad, 2, 0, &c) == SF_ERR_INVALID);
    CHECK(sf_shape_cube(&ctx, same, 2, 0, &c) == SF_ERR_INVALID);
    CHECK(sf_shape_cube(&ctx, p, 0, 0, &c) == SF_ERR_INVALID);
}

/* Independent overlap test: clip the triangle by the box's six planes (Sutherland-Hodgman);
   anything left means they overlap. */
static int clip_overlap(const double tri[3][3], const double lo[3], const double hi[3])
{
    double poly[16][3], tmp[16][3];
    int n = 3, i, k, s;
    memcpy(poly, tri, sizeof(double) * 9);
    for (k = 0; k < 3; k++)
        for (s = 0; s < 2; s++) {
            int m = 0;
            for (i = 0; i < n; i++) {
                const double *a = poly[i], *b = poly[(i + 1) % n];
                double da = s ? hi[k] - a[k] : a[k] - lo[k], db = s ? hi[k] - b[k] : b[k] - lo[k];
                if (da >= 0) { memcpy(tmp[m++], a, sizeof(double) * 3); }
                if ((da >= 0) != (db >= 0)) {
                    double t = da / (da - db);
                    int c;
                    for (c = 0; c < 3; c++) tmp[m][c] = a[c] + t * (b[c] - a[c]);
                    m++;
                }
            }
            n = m;
            if (n == 0) return 0;
            memcpy(poly, tmp, sizeof(double) * 3 * (size_t)n);
        }
    return 1;
}

static void random_triangles(sf_context *ctx, sf_mesh *m, int n, uint64_t seed, float size)
{
    sf_rng rng;
    int i, k;
    sf_rng_seed(&rng, seed, 1);
    sf_mesh_alloc(ctx, m, 3 * n, n, 0, 0);
    for (i = 0; i < n; i++) {
        float c[3];
        for (k = 0; k < 3; k++) c[k] = sf_rng_uniform(&rng) * 2 - 1;
        for (k = 0; k < 9; k++) m->positions[9 * i + k] = c[k % 3] + (sf_rng_uniform(&rng) - 0.5f) * size;
        m->faces[3 * i] = 3 * i; m->faces[3 * i + 1] = 3 * i + 1; m->faces[3 * i + 2] = 3 * i + 2;
    }
}

static void test_voxelize_vs_clipping(void)
{
    sf_context ctx = {0};
    sf_mesh m;
    sf_voxelize_options o;
    sf_voxel_grid g;
    int R = 12, a, b, c, f, wrong = 0, occupied = 0;
    random_triangles(&ctx, &m, 60, 7, 0.6f);   /* triangles of about 4 voxels, some slivers */
    memset(&o, 0, sizeof o);
    o.res = R;
    CHECK(sf_voxelize_mesh(&ctx, &m, &o, &g) == SF_OK);
    for (a = 0; a < R; a++)
        for (b = 0; b < R; b++)
            for (c = 0; c < R; c++) {
                double lo[3], hi[3];
                int k, any = 0;
                int ijk[3];
                ijk[0] = a; ijk[1] = b; ijk[2] = c;
                for (k = 0; k < 3; k++) {
                    double h = ((double)g.cube.hi[k] - g.cube.lo[k]) / R;
                    lo[k] = g.cube.lo[k] + ijk[k] * h;
                    hi[k] = lo[k] + h;
                }
                for (f = 0; f < m.n_faces && !any; f++) {
                    double t[3][3];
                    int i;
                    for (i = 0; i < 3; i++) for (k = 0; k < 3; k++) t[i][k] = m.positions[3 * m.faces[3 * f + i] + k];
                    any = clip_overlap((const double(*)[3])t, lo, hi);
                }
                wrong += any != g.occ[(a * R + b) * R + c];
                occupied += any;
            }
    /* random coordinates never touch a voxel face exactly, so both tests must agree everywhere */
    CHECK(wrong == 0);
    CHECK(occupied > 100);
    if (wrong) printf("  %d of %d voxels differ (%d occupied)\n", wrong, R * R * R, occupied);
    sf_voxel_grid_free(&g);
    sf_mesh_free(&m);
    sf_context_release(&ctx);
}

static void test_voxelize_threads_and_fill(void)
{
    sf_context c1 = {0}, c2 = {0};
    sf_thread_pool *pool = sf_thread_pool_create(2);
    sf_mesh m;
    sf_voxelize_options o;
    sf_voxel_grid g1, g2;
    float ctr[3] = {0, 0, 0};
    int R = 32, a, b, c, bad = 0;
    double h, r = 1;
    sf_context_set_thread_pool(&c2, pool);
    CHECK(make_sphere(&c1, &m, 48, 96, 1.0f, ctr));
    memset(&o, 0, sizeof o);
    o.res = R;
    o.fill = 1;
    CHECK(sf_voxelize_mesh(&c1, &m, &o, &g1) == SF_OK);
    CHECK(sf_voxelize_mesh(&c2, &m, &o, &g2) == SF_OK);
    CHECK(memcmp(g1.occ, g2.occ, (size_t)R * R * R) == 0);
    /* solid sphere: voxels wholly inside are filled, voxels wholly outside are empty */
    h = (g1.cube.hi[0] - g1.cube.lo[0]) / R;
    for (a = 0; a < R; a++)
        for (b = 0; b < R; b++)
            for (c = 0; c < R; c++) {
                double x = g1.cube.lo[0] + (a + 0.5) * h, y = g1.cube.lo[1] + (b + 0.5) * h, z = g1.cube.lo[2] + (c + 0.5) * h;
                double d = sqrt(x * x + y * y + z * z), slack = 0.87 * h + 0.01;   /* half diagonal + tessellation sag */
                int v = g1.occ[(a * R + b) * R + c];
                if (d < r - slack && !v) bad++;
                if (d > r + slack && v) bad++;
            }
    CHECK(bad == 0);
    /* the shell alone: the center is empty, and filling it gives the solid again */
    o.fill = 0;
    sf_voxel_grid_free(&g2);
    CHECK(sf_voxelize_mesh(&c1, &m, &o, &g2) == SF_OK);
    CHECK(g2.occ[(R / 2 * R + R / 2) * R + R / 2] == 0);
    CHECK(sf_voxel_count(&g2) < sf_voxel_count(&g1));
    CHECK(sf_voxel_fill(&c1, &g2) == SF_OK);
    CHECK(memcmp(g1.occ, g2.occ, (size_t)R * R * R) == 0);
    sf_voxel_grid_free(&g1);
    sf_voxel_grid_free(&g2);
    sf_mesh_free(&m);
    sf_context_release(&c1);
    sf_context_release(&c2);
    sf_thread_pool_destroy(pool);
}

static void test_voxelize_points(void)
{
    sf_context ctx = {0};
    sf_voxelize_options o;
    sf_voxel_grid g;
    float p[12] = {0, 0, 0, 1, 1, 1, 0.5f, 0.25f, 0.75f, 2, 0, 0};
    int outside;
    memset(&o, 0, sizeof o);
    o.res = 4;
    o.use_cube = 1;
    o.cube.lo[0] = o.cube.lo[1] = o.cube.lo[2] = 0;
    o.cube.hi[0] = o.cube.hi[1] = o.cube.hi[2] = 1;
    CHECK(sf_voxelize_points(&ctx, p, 4, &o, &g, &outside) == SF_OK);
    CHECK(outside == 1);
    CHECK(sf_voxel_count(&g) == 3);
    CHECK(g.occ[0] == 1);
    CHECK(g.occ[(3 * 4 + 3) * 4 + 3] == 1);          /* the upper corner goes to the last voxel */
    CHECK(g.occ[(2 * 4 + 1) * 4 + 3] == 1);          /* x slowest, z fastest */
    sf_voxel_grid_free(&g);
    o.res = SF_VOXEL_MAX_RES + 1;
    CHECK(sf_voxelize_points(&ctx, p, 4, &o, &g, NULL) == SF_ERR_RANGE);
    sf_context_release(&ctx);
}


static void test_binvox(void)
{
    sf_context ctx = {0};
    sf_voxel_grid g, h;
    sf_cube cube = {{-1.5f, 0.25f, 3}, {1.5f, 3.25f, 6}};
    sft_buf b = {NULL, 0, 0, 0};
    size_t i;
    sf_rng rng;
    /* runs 0 x1, 1 x2, 0 x1, 1 x1, 0 x3: file positions 1, 2 and 4 are set */
    static const unsigned char known[] = "#binvox 1\ndim 2 2 2\ntranslate 0 0 0\nscale 2\ndata\n\x00\x01\x01\x02\x00\x01\x01\x01\x00\x03";
    CHECK(sf_voxel_grid_alloc(&ctx, &g, 5, &cube) == SF_OK);
    sf_rng_seed(&rng, 3, 0);
    for (i = 0; i < 125; i++) g.occ[i] = sf_rng_below(&rng, 3) == 0;
    CHECK(sf_binvox_save_to_func(&ctx, &g, sft_buf_write, &b) == SF_OK);
    CHECK(sf_binvox_load_memory(&ctx, b.p, b.len, "mem", &h) == SF_OK);
    CHECK(h.res == 5 && memcmp(g.occ, h.occ, 125) == 0);
    CHECK(h.cube.lo[0] == cube.lo[0] && h.cube.lo[1] == cube.lo[1] && h.cube.hi[2] == cube.hi[2]);
    sf_voxel_grid_free(&h);
    /* truncated at every length, never a crash; only the whole file loads */
    for (i = 0; i < b.len; i++) {
        sf_result r = sf_binvox_load_memory(&ctx, b.p, i, "mem", &h);
        CHECK(r != SF_OK);
        if (r == SF_OK) sf_voxel_grid_free(&h);
    }
    CHECK(sf_binvox_load_memory(&ctx, known, sizeof known - 1, "known", &h) == SF_OK);
    CHECK(h.res == 2 && h.cube.hi[0] == 2);
    /* file order y, z, x = 0..7: value 1 at positions 1 (y1 z0 x0), 2 (y0 z1 x0), 4 (y0 z0 x1) */
    CHECK(h.occ[(0 * 2 + 1) * 2 + 0] == 1 && h.occ[(0 * 2 + 0) * 2 + 1] == 1 && h.occ[(1 * 2 + 0) * 2 + 0] == 1);
    CHECK(sf_voxel_count(&h) == 3);
    sf_voxel_grid_free(&h);
    {
#define BAD(x) {x, sizeof(x) - 1}
        static const struct { const char *s; size_t n; } bad[] = {
            BAD("#binvox 3\ndim 2 2 2\ndata\n\x00\x08"),          /* version */
            BAD("#binvox 1\ndim 2 2 3\ndata\n\x00\x0c"),          /* not cubic */
            BAD("#binvox 1\ndim 2 2 2\ndata\n\x00\x09"),          /* a run too long */
            BAD("#binvox 1\ndim 2 2 2\ndata\n\x02\x08"),          /* value 2 in version 1 */
            BAD("#binvox 1\ndim 2 2 2\nscale -1\ndata\n\x00\x08"),
            BAD("#binvox 1\ndim 2 2 2\nbogus 1\ndata\n\x00\x08"),
            BAD("#binvox 1\ndim 2 2 2\ndata\n\x00\x08\x00"),     /* bytes after the end */
            BAD("#binvox 1\ndim 99999 99999 99999\ndata\n"),
            BAD("#binvox 1\ndata\n"),
            BAD("hello"),
            BAD("#binvox 1\ndim 2 2 2\ntranslate 0 0 0\0 junk\ndata\n\x00\x08"),   /* a NUL hiding the rest of a line */
            /* far from the origin a unit scale vanishes in float32: the saved file would not load */
            BAD("#binvox 1\ndim 2 2 2\ntranslate 0 62322557 0\nscale 1\ndata\n\x00\x08"),
        };
#undef BAD
        for (i = 0; i < sizeof bad / sizeof bad[0]; i++) {
            sf_result r = sf_binvox_load_memory(&ctx, bad[i].s, bad[i].n, "bad", &h);
            CHECK(r != SF_OK);
            if (r == SF_OK) { printf("  bad case %d loaded\n", (int)i); sf_voxel_grid_free(&h); }
        }
        /* version 2 values load as occupied */
        CHECK(sf_binvox_load_memory(&ctx, "#binvox 2\ndim 2 2 2\ndata\n\x07\x08", 27, "v2", &h) == SF_OK);
        CHECK(sf_voxel_count(&h) == 8);
        sf_voxel_grid_free(&h);
    }
    free(b.p);
    sf_voxel_grid_free(&g);
    sf_context_release(&ctx);
}

static int cmp_i64(const void *a, const void *b)
{
    int64_t x = *(const int64_t *)a, y = *(const int64_t *)b;
    return x < y ? -1 : x > y;
}

/* Every directed edge once and its reverse once: closed, consistently oriented, manifold edges. */
static int check_closed_oriented(const sf_mesh *m, int *euler)
{
    sf_context ctx = {0};
    sf_mesh_edges e;
    int64_t *keys = (int64_t *)malloc(sizeof(int64_t) * 3 * (size_t)m->n_faces + 8);
    int f, k, ok = 1;
    size_t n = 0, i;
    for (f = 0; f < m->n_faces; f++)
        for (k = 0; k < 3; k++) keys[n++] = (int64_t)m->faces[3 * f + k] * m->n_vertices + m->faces[3 * f + (k + 1) % 3];
    for (i = 0; i < n; i++) {
        int64_t a = keys[i] / m->n_vertices, b = keys[i] % m->n_vertices;
        if (a == b) ok = 0;
    }
    /* sort and look for duplicates and missing reverses */
    qsort(keys, n, sizeof(int64_t), cmp_i64);
    for (i = 0; i + 1 < n; i++) if (keys[i] == keys[i + 1]) ok = 0;
    for (i = 0; i < n && ok; i++) {
        int64_t a = keys[i] / m->n_vertices, b = keys[i] % m->n_vertices, rev = b * m->n_vertices + a;
        if (!bsearch(&rev, keys, n, sizeof(int64_t), cmp_i64)) ok = 0;
    }
    if (sf_mesh_edges_build(&ctx, m, &e) == SF_OK) {
        *euler = m->n_vertices - e.n_edges + m->n_faces;
        sf_mesh_edges_free(&e);
    }
    free(keys);
    sf_context_release(&ctx);
    return ok;
}

static double mesh_volume(const sf_mesh *m)
{
    double v = 0;
    int f;
    for (f = 0; f < m->n_faces; f++) {
        const float *a = m->positions + 3 * m->faces[3 * f], *b = m->positions + 3 * m->faces[3 * f + 1], *c = m->positions + 3 * m->faces[3 * f + 2];
        v += (a[0] * ((double)b[1] * c[2] - (double)b[2] * c[1]) - a[1] * ((double)b[0] * c[2] - (double)b[2] * c[0]) +
              a[2] * ((double)b[0] * c[1] - (double)b[1] * c[0])) / 6;
    }
    return v;
}

static void test_marching_cubes_sphere(void)
{
    sf_context ctx = {0};
    int n = 64, i, j, k, euler = 0;
    float *v = (float *)malloc(sizeof(float) * n * n * n), origin[3] = {-1, -1, -1}, sp = 2.0f / (n - 1);
    double r = 0.8, area, vol, pi = 3.14159265358979;
    sf_mesh m;
    for (i = 0; i < n; i++)
        for (j = 0; j < n; j++)
            for (k = 0; k < n; k++) {
                double x = -1 + i * sp, y = -1 + j * sp, z = -1 + k * sp;
                v[(i * n + j) * n + k] = (float)(r - sqrt(x * x + y * y + z * z));   /* -sdf: positive inside */
            }
    CHECK(sf_marching_cubes(&ctx, v, n, n, n, 0, origin, sp, &m) == SF_OK);
    area = sf_mesh_area(&m);
    vol = mesh_volume(&m);
    /* the inscribed polyhedron of a sphere sampled at 50 cells per diameter: about 0.1% small */
    printf("  sphere at 64^3: area %.4f%%, volume %.4f%% of the true sphere\n", 100 * (area / (4 * pi * r * r) - 1), 100 * (vol / (4.0 / 3 * pi * r * r * r) - 1));
    CHECK_NEAR(area / (4 * pi * r * r), 1, 0.005);
    CHECK_NEAR(vol / (4.0 / 3 * pi * r * r * r), 1, 0.005);   /* positive: outward orientation */
    CHECK(check_closed_oriented(&m, &euler));
    CHECK(euler == 2);
    sf_mesh_free(&m);
    /* a solid that touches the grid's border is closed by the virtual outside */
    for (i = 0; i < n * n * n; i++) v[i] = 1;
    CHECK(sf_marching_cubes(&ctx, v, n, n, n, 0.5f, origin, sp, &m) == SF_OK);
    CHECK(check_closed_oriented(&m, &euler) && euler == 2);
    CHECK(mesh_volume(&m) > 8.0);                      /* the whole box, half a spacing beyond */
    sf_mesh_free(&m);
    v[0] = NAN;
    CHECK(sf_marching_cubes(&ctx, v, n, n, n, 0.5f, origin, sp, &m) == SF_ERR_INVALID);
    free(v);
    sf_context_release(&ctx);
}

static void test_marching_cubes_random(void)
{
    sf_context ctx = {0};
    sf_rng rng;
    int n = 10, trial, i, bad = 0;
    float v[1000], origin[3] = {0, 0, 0};
    sf_rng_seed(&rng, 11, 0);
    /* random fields hit every case, ambiguous faces included */
    for (trial = 0; trial < 40; trial++) {
        sf_mesh m;
        int euler = 0;
        for (i = 0; i < n * n * n; i++) v[i] = sf_rng_uniform(&rng) - 0.5f;
        if (sf_marching_cubes(&ctx, v, n, n, n, 0, origin, 1, &m) != SF_OK) { bad++; continue; }
        if (!check_closed_oriented(&m, &euler)) bad++;
        if (mesh_volume(&m) <= 0) bad++;
        sf_mesh_free(&m);
    }
    CHECK(bad == 0);
    sf_context_release(&ctx);
}

/* Far and huge input: a triangle from -1e30 to 1e30 through an explicit cube marks the plane's
   voxels; coordinates near FLT_MAX cannot make a cube; nothing overflows on the way. */
static void test_voxelize_extremes(void)
{
    sf_context ctx = {0};
    sf_mesh m;
    sf_voxelize_options o;
    sf_voxel_grid g;
    sf_cube c;
    float big[6] = {-3.2e38f, 0, 0, 3.2e38f, 1, 1};   /* side 7e38 with the margin */
    int a, b, k, on_plane = 1;
    CHECK(sf_mesh_alloc(&ctx, &m, 3, 1, 0, 0) == SF_OK);
    /* the plane z = 0.3 */
    m.positions[0] = -1e30f; m.positions[1] = -1e30f; m.positions[2] = 0.3f;
    m.positions[3] = 1e30f; m.positions[4] = -1e30f; m.positions[5] = 0.3f;
    m.positions[6] = 0; m.positions[7] = 1e30f; m.positions[8] = 0.3f;
    m.faces[0] = 0; m.faces[1] = 1; m.faces[2] = 2;
    memset(&o, 0, sizeof o);
    o.res = 10;
    o.use_cube = 1;
    for (k = 0; k < 3; k++) { o.cube.lo[k] = 0; o.cube.hi[k] = 1; }
    CHECK(sf_voxelize_mesh(&ctx, &m, &o, &g) == SF_OK);
    for (a = 0; a < 10; a++)
        for (b = 0; b < 10; b++) on_plane &= g.occ[(a * 10 + b) * 10 + 3] == 1;
    CHECK(on_plane && sf_voxel_count(&g) == 100);
    sf_voxel_grid_free(&g);
    sf_mesh_free(&m);
    CHECK(sf_shape_cube(&ctx, big, 2, 0, &c) == SF_ERR_RANGE);
    sf_context_release(&ctx);
}

int main(void)
{
    RUN(test_shape_cube);
    RUN(test_voxelize_extremes);
    RUN(test_voxelize_vs_clipping);
    RUN(test_voxelize_threads_and_fill);
    RUN(test_voxelize_points);
    RUN(test_binvox);
    RUN(test_marching_cubes_sphere);
    RUN(test_marching_cubes_random);
    TEST_MAIN_END();
}
