/* Ray casting and depth scans: the BVH against brute force, rays against a sphere, scans
   (coverage, exact hits on a deformed copy, options, threads), cameras, mesh subdivision. */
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

static const float origin0[3] = {0, 0, 0};

/* The nearest hit over all triangles, with the BVH's own rules (both sides, lower face on ties). */
static int brute_raycast(const sf_mesh *m, const float *o, const float *d, sf_ray_hit *hit)
{
    int f, found = 0;
    float best = FLT_MAX;
    for (f = 0; f < m->n_faces; f++) {
        const float *a = m->positions + 3 * m->faces[3 * f], *b = m->positions + 3 * m->faces[3 * f + 1], *c = m->positions + 3 * m->faces[3 * f + 2];
        float tri[9], t, u, v;
        int k;
        for (k = 0; k < 3; k++) { tri[k] = a[k]; tri[3 + k] = b[k] - a[k]; tri[6 + k] = c[k] - a[k]; }
        if (sf__ray_tri(o, d, tri, &t, &u, &v) && t > 0 && t < best) { best = t; hit->face = f; found = 1; }
    }
    hit->t = best;
    return found;
}

static void test_bvh_vs_brute_force(void)
{
    sf_context ctx = {0};
    sf_mesh m, extra;
    sf_bvh bvh;
    sf_rng rng;
    float c2[3] = {0.4f, 0.1f, -0.2f};
    int i, k, mismatch = 0, hits = 0;
    CHECK(make_sphere(&ctx, &m, 20, 40, 1.0f, origin0));
    CHECK(make_sphere(&ctx, &extra, 8, 12, 0.3f, c2));   /* a second surface inside the first */
    CHECK(mesh_append(&ctx, &m, &extra));
    sf_mesh_free(&extra);
    CHECK(sf_bvh_build(&ctx, &m, &bvh) == SF_OK);
    CHECK(bvh.n_tris == m.n_faces && bvh.n_nodes < 2 * m.n_faces);
    sf_rng_seed(&rng, 6, 0);
    for (i = 0; i < 3000; i++) {
        float o[3], d[3];
        sf_ray_hit h1, h2;
        int r1, r2;
        for (k = 0; k < 3; k++) { o[k] = 3 * (sf_rng_uniform(&rng) - 0.5f); d[k] = sf_rng_uniform(&rng) - 0.5f; }
        r1 = sf_bvh_raycast(&bvh, o, d, FLT_MAX, &h1);
        r2 = brute_raycast(&m, o, d, &h2);
        if (r1 != r2 || (r1 && (h1.face != h2.face || h1.t != h2.t))) mismatch++;
        hits += r1;
        if (r1) CHECK_NEAR(h1.bary[0] + h1.bary[1] + h1.bary[2], 1, 1e-6);
    }
    CHECK(mismatch == 0);
    CHECK(hits > 500);
    sf_bvh_free(&bvh);
    /* 200 copies of one triangle: all centroids equal (split by count); equal t goes to face 0 */
    {
        sf_mesh same;
        float o[3] = {0.2f, 0.2f, 1}, d[3] = {0, 0, -1};
        sf_ray_hit h;
        CHECK(sf_mesh_alloc(&ctx, &same, 3, 200, 0, 0) == SF_OK);
        same.positions[3] = 1; same.positions[7] = 1;
        for (i = 0; i < 200; i++) { same.faces[3 * i] = 0; same.faces[3 * i + 1] = 1; same.faces[3 * i + 2] = 2; }
        CHECK(sf_bvh_build(&ctx, &same, &bvh) == SF_OK);
        CHECK(sf_bvh_raycast(&bvh, o, d, FLT_MAX, &h) == 1 && h.face == 0 && h.t == 1);
        CHECK_NEAR(h.bary[1], 0.2, 1e-6);
        CHECK(sf_bvh_raycast(&bvh, o, d, 0.5f, &h) == 0);      /* beyond t_max */
        sf_mesh_free(&same);
    }
    printf("  3000 random rays, %d hits, BVH = brute force on every one\n", hits);
    sf_bvh_free(&bvh);
    sf_mesh_free(&m);
    sf_context_release(&ctx);
}

static void test_rays_vs_sphere(void)
{
    sf_context ctx = {0};
    sf_mesh m;
    sf_bvh bvh;
    sf_rng rng;
    int i, k, rings = 64, misses = 0;
    double worst = 0, sag = 1 - cos(3.14159265358979 / rings);   /* the largest gap to the true sphere */
    CHECK(make_sphere(&ctx, &m, rings, 2 * rings, 1.0f, origin0));
    CHECK(sf_bvh_build(&ctx, &m, &bvh) == SF_OK);
    sf_rng_seed(&rng, 8, 0);
    for (i = 0; i < 2000; i++) {
        /* from a point at distance 3 towards a random point within radius 0.9 of the center */
        float o[3], d[3], tgt[3];
        sf_ray_hit h;
        double dd = 0, od = 0, oo = 0, disc, t_true;
        for (k = 0; k < 3; k++) { o[k] = (float)sf_rng_normal(&rng); tgt[k] = 0.5f * (float)sf_rng_normal(&rng); }
        {
            float n = sqrtf(o[0] * o[0] + o[1] * o[1] + o[2] * o[2]), tn = sqrtf(tgt[0] * tgt[0] + tgt[1] * tgt[1] + tgt[2] * tgt[2]);
            for (k = 0; k < 3; k++) { o[k] *= 3 / n; if (tn > 0.9f) tgt[k] *= 0.9f / tn; }
        }
        for (k = 0; k < 3; k++) { d[k] = tgt[k] - o[k]; dd += (double)d[k] * d[k]; od += (double)o[k] * d[k]; oo += (double)o[k] * o[k]; }
        if (!sf_bvh_raycast(&bvh, o, d, FLT_MAX, &h)) { misses++; continue; }
        disc = od * od - dd * (oo - 1);
        t_true = (-od - sqrt(disc)) / dd;
        /* the distance along the ray, in units of length, to the true sphere */
        worst = fmax(worst, fabs(h.t - t_true) * sqrt(dd));
    }
    CHECK(misses == 0);
    /* a ray meets the polyhedron at most sag / cos(angle) inside the sphere; the targets keep
       the incidence angle below 65 degrees (sin = 0.9) */
    CHECK(worst <= sag / 0.42 + 1e-5);
    printf("  largest distance to the true sphere along the ray: %.2e (sag %.2e)\n", worst, sag);
    sf_bvh_free(&bvh);
    sf_mesh_free(&m);
    sf_context_release(&ctx);
}

static void test_depth_scan(void)
{
    sf_context c1 = {0}, c2 = {0};
    sf_thread_pool *pool = sf_thread_pool_create(2);
    sf_mesh m, big;
    sf_bvh bvh;
    sf_scan_options o;
    sf_scan s, s2;
    int i, bad = 0;
    double expect, pi = 3.14159265358979, tan_half = tan(22.5 * pi / 180), r_pix;
    sf_context_set_thread_pool(&c2, pool);
    CHECK(make_sphere(&c1, &m, 64, 128, 1.0f, origin0));
    CHECK(sf_bvh_build(&c1, &m, &bvh) == SF_OK);
    memset(&o, 0, sizeof o);
    o.camera.position[2] = 4;                         /* looking down -z at the sphere */
    CHECK(sf_depth_scan(&c1, &bvh, &m, &o, &s) == SF_OK);
    /* the sphere's outline: a disc of angular radius asin(1/4); 480 pixels span tan(22.5 deg) x 2 */
    r_pix = tan(asin(0.25)) / tan_half * 240;
    expect = pi * r_pix * r_pix;
    printf("  %d of 640 x 480 pixels see the sphere (a disc of %.0f expected)\n", s.n_points, expect);
    CHECK(fabs(s.n_points - expect) < 0.01 * expect);
    for (i = 0; i < s.n_points; i++) {
        const float *p = s.points + 3 * i, *n = s.normals + 3 * i;
        double r = sqrt((double)p[0] * p[0] + (double)p[1] * p[1] + (double)p[2] * p[2]);
        if (fabs(r - 1) > 2e-3 || p[2] < 0 || n[2] <= 0) bad++;     /* on the near half, facing the camera */
        if (i && s.pixel[i] <= s.pixel[i - 1]) bad++;
        if (fabs(s.bary[3 * i] + s.bary[3 * i + 1] + s.bary[3 * i + 2] - 1) > 1e-6) bad++;
    }
    CHECK(bad == 0);
    /* the image is not mirrored: a point right of the center in the image has x > 0 (camera right
       is +x when looking down -z with y up), and a point in the upper half has y > 0 */
    for (i = 0; i < s.n_points; i++) {
        int px = s.pixel[i] % 640, py = s.pixel[i] / 640;
        if ((px > 330 && s.points[3 * i] <= 0) || (py < 230 && s.points[3 * i + 1] <= 0)) bad++;
    }
    CHECK(bad == 0);
    /* threads: the same bits */
    CHECK(sf_depth_scan(&c2, &bvh, &m, &o, &s2) == SF_OK);
    CHECK(s2.n_points == s.n_points && memcmp(s.points, s2.points, sizeof(float) * 3 * s.n_points) == 0);
    sf_scan_free(&s2);
    /* the same hits on a deformed copy (scaled by 2): exactly twice the points */
    CHECK(sf_mesh_alloc(&c1, &big, m.n_vertices, m.n_faces, 0, 0) == SF_OK);
    for (i = 0; i < 3 * m.n_vertices; i++) big.positions[i] = 2 * m.positions[i];
    memcpy(big.faces, m.faces, sizeof(int32_t) * 3 * m.n_faces);
    {
        float *q = (float *)malloc(sizeof(float) * 3 * s.n_points);
        CHECK(sf_mesh_points_at(&c1, &big, s.face, s.bary, s.n_points, q) == SF_OK);
        for (i = 0; i < 3 * s.n_points; i++) if (q[i] != 2 * s.points[i]) bad++;
        CHECK(bad == 0);
        free(q);
    }
    sf_mesh_free(&big);
    /* stride 4 and a depth limit in front of the sphere */
    {
        int n_full = s.n_points;
        sf_scan_free(&s);
        o.stride = 4;
        CHECK(sf_depth_scan(&c1, &bvh, &m, &o, &s) == SF_OK);
        CHECK(abs(s.n_points * 16 - n_full) < 0.03 * n_full);
        for (i = 0; i < s.n_points; i++) if ((s.pixel[i] % 640) % 4 || (s.pixel[i] / 640) % 4) bad++;
        CHECK(bad == 0);
        sf_scan_free(&s);
        o.max_depth = 3.2f;                           /* depth along the axis: sees z >= 0.8 */
        CHECK(sf_depth_scan(&c1, &bvh, &m, &o, &s) == SF_OK);
        for (i = 0; i < s.n_points; i++) if (4 - s.points[3 * i + 2] > 3.2f + 1e-4f) bad++;
        CHECK(bad == 0 && s.n_points > 0 && s.n_points < n_full / 16);
        sf_scan_free(&s);
    }
    /* bad cameras */
    o.max_depth = 0;
    o.camera.position[2] = 0;
    CHECK(sf_depth_scan(&c1, &bvh, &m, &o, &s) == SF_ERR_INVALID);   /* position = target */
    o.camera.position[2] = 4;
    o.camera.fov_y_degrees = 190;
    CHECK(sf_depth_scan(&c1, &bvh, &m, &o, &s) == SF_ERR_RANGE);
    o.camera.fov_y_degrees = 0;
    o.camera.up[2] = 1;                               /* parallel to the view */
    CHECK(sf_depth_scan(&c1, &bvh, &m, &o, &s) == SF_ERR_INVALID);
    sf_bvh_free(&bvh);
    sf_mesh_free(&m);
    sf_context_release(&c1);
    sf_context_release(&c2);
    sf_thread_pool_destroy(pool);
}

static void test_camera_around(void)
{
    sf_context ctx = {0};
    sf_mesh m;
    sf_bvh bvh;
    sf_cube cube;
    sf_rng rng;
    int trial, i;
    CHECK(make_sphere(&ctx, &m, 32, 64, 1.0f, origin0));
    CHECK(sf_bvh_build(&ctx, &m, &bvh) == SF_OK);
    CHECK(sf_shape_cube(&ctx, m.positions, m.n_vertices, 0, &cube) == SF_OK);
    sf_rng_seed(&rng, 12, 0);
    for (trial = 0; trial < 5; trial++) {
        sf_scan_options o;
        sf_scan s;
        int border = 0;
        memset(&o, 0, sizeof o);
        sf_camera_around(&cube, &rng, 0, &o.camera);
        o.stride = 2;
        CHECK(sf_depth_scan(&ctx, &bvh, &m, &o, &s) == SF_OK);
        /* the whole shape is in view: something is seen, nothing at the image's border */
        for (i = 0; i < s.n_points; i++) {
            int px = s.pixel[i] % 640, py = s.pixel[i] / 640;
            if (px < 2 || py < 2 || px >= 638 || py >= 478) border++;
        }
        CHECK(s.n_points > 1000 && border == 0);
        sf_scan_free(&s);
    }
    sf_bvh_free(&bvh);
    sf_mesh_free(&m);
    sf_context_release(&ctx);
}

static void test_subdivide(void)
{
    sf_context ctx = {0};
    sf_mesh m;
    sf_mesh_edges e;
    int v0, f0, e0;
    double a0;
    CHECK(make_sphere(&ctx, &m, 6, 8, 1.0f, origin0));
    CHECK(sf_mesh_edges_build(&ctx, &m, &e) == SF_OK);
    v0 = m.n_vertices; f0 = m.n_faces; e0 = e.n_edges; a0 = sf_mesh_area(&m);
    sf_mesh_edges_free(&e);
    CHECK(sf_mesh_subdivide(&ctx, &m) == SF_OK);
    CHECK(m.n_vertices == v0 + e0 && m.n_faces == 4 * f0);
    CHECK_NEAR(sf_mesh_area(&m), a0, 1e-6 * a0);      /* midpoints: the same surface */
    CHECK(sf_mesh_edges_build(&ctx, &m, &e) == SF_OK);
    {
        int i, closed = 1;
        for (i = 0; i < e.n_edges; i++) closed &= e.face_count[i] == 2;
        CHECK(closed);
        CHECK(m.n_vertices - e.n_edges + m.n_faces == 2);
    }
    sf_mesh_edges_free(&e);
    sf_mesh_free(&m);
    sf_context_release(&ctx);
}

int main(void)
{
    RUN(test_bvh_vs_brute_force);
    RUN(test_rays_vs_sphere);
    RUN(test_depth_scan);
    RUN(test_camera_around);
    RUN(test_subdivide);
    TEST_MAIN_END();
}
