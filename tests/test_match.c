/* Matching data, rulers and baselines: remeshing (manifold, genus, angles, exact surface places,
   shared vertices), body templates (size, closed manifold, genus 0, no self-intersection), exact
   ground truth, topological noise and partial views, determinism, the metrics against brute
   force, the eigensolver against SciPy, the rigid baseline on a rigid motion, bad input. */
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
static sf_body_template human;   /* built once: ~4 s */

/* a closed genus-0 blob without symmetries (distinct eigenvalues): a bumpy ellipsoid */
static void make_blob(sf_mesh *m, int rings, int segs)
{
    const float c[3] = {0, 0, 0};
    int v;
    CHECK(make_sphere(&ctx, m, rings, segs, 1.0f, c));
    for (v = 0; v < m->n_vertices; v++) {
        float *p = m->positions + 3 * v;
        float bump = 1 + 0.15f * sinf(3 * p[0] + 1) * cosf(2 * p[1]) + 0.12f * sinf(2.5f * p[2] + 0.7f) * (1 + p[0]);
        p[0] *= 1.3f * bump; p[1] *= 0.8f * bump; p[2] *= 0.6f;
    }
    sf_mesh_compute_normals(&ctx, m);
}

static void test_remesh(void)
{
    sf_mesh in, a, b;
    sf_surface_locs la, lb;
    sf_remesh_options o;
    sf_remesh_report ra;
    sf_kdtree t;
    int genus = -1, v, shared = 0;
    double worst = 0;
    memset(&in, 0, sizeof in);
    make_blob(&in, 60, 90);
    memset(&o, 0, sizeof o);
    o.target_vertices = 2000; o.seed = 1;
    CHECK(sf_mesh_remesh(&ctx, &in, &o, &a, &la, &ra) == SF_OK);
    /* within 5% of the count asked for (the length is steered toward it for 6 rounds) */
    CHECK(abs(a.n_vertices - 2000) < 100);
    CHECK(sf_mesh_check_closed_manifold(&ctx, &a, &genus) == SF_OK);
    CHECK(genus == 0);
    /* isotropic: measured 31-36 degrees at the worst, valences 4..8; these bounds leave room */
    CHECK(ra.min_angle_degrees > 20);
    CHECK(ra.valence_min >= 3 && ra.valence_max <= 10);
    for (v = 0; v < a.n_vertices; v++) {   /* each vertex is exactly its surface place on the input */
        float p[3];
        sf__locs_point(&in, la.face[v], la.bary + 3 * v, p);
        if (sf__dist3f(p, a.positions + 3 * v) > worst) worst = sf__dist3f(p, a.positions + 3 * v);
        CHECK(la.bary[3 * v] >= -1e-5f && la.bary[3 * v + 1] >= -1e-5f && la.bary[3 * v + 2] >= -1e-5f);
    }
    CHECK(worst < 1e-5);   /* float rounding of a barycentric sum of coordinates near 1 */
    o.seed = 2;
    CHECK(sf_mesh_remesh(&ctx, &in, &o, &b, &lb, NULL) == SF_OK);
    CHECK(sf_kdtree_build(&ctx, b.positions, b.n_vertices, &t) == SF_OK);
    for (v = 0; v < a.n_vertices; v++) { float d2; sf_kdtree_nearest(&t, a.positions + 3 * v, &d2); shared += d2 < 1e-12f; }
    CHECK(shared < a.n_vertices / 100);   /* another seed: almost no vertex in common (measured 0) */
    {   /* a non-uniform density: the edge lengths spread more */
        sf_mesh c;
        sf_surface_locs lc;
        sf_remesh_report rc;
        o.density_variation = 1;
        CHECK(sf_mesh_remesh(&ctx, &in, &o, &c, &lc, &rc) == SF_OK);
        CHECK(sf_mesh_check_closed_manifold(&ctx, &c, NULL) == SF_OK);
        sf_mesh_free(&c); sf_surface_locs_free(&lc);
    }
    {   /* an open mesh is refused with a message */
        sf_mesh open;
        sf_surface_locs lo;
        CHECK(sf_mesh_copy(&ctx, &in, &open) == SF_OK);
        open.n_faces -= 1;
        CHECK(sf_mesh_remesh(&ctx, &open, &o, &a, &lo, NULL) == SF_ERR_INVALID);
        CHECK(strstr(ctx.message, "closed") != NULL);
        sf_mesh_free(&open);
    }
    sf_kdtree_free(&t);
    sf_mesh_free(&in); sf_mesh_free(&a); sf_mesh_free(&b);
    sf_surface_locs_free(&la); sf_surface_locs_free(&lb);
}

static void test_kdtree(void)
{
    float pts[3 * 500], q[3];
    sf_rng rng;
    sf_kdtree t;
    int i, k, trial;
    sf_rng_seed(&rng, 3, 0);
    for (i = 0; i < 3 * 500; i++) pts[i] = (float)sf_rng_below(&rng, 8);   /* many ties */
    CHECK(sf_kdtree_build(&ctx, pts, 500, &t) == SF_OK);
    for (trial = 0; trial < 300; trial++) {
        float best = FLT_MAX, d2;
        int bi = -1, got;
        for (k = 0; k < 3; k++) q[k] = sf_rng_uniform(&rng) * 8;
        for (i = 0; i < 500; i++) {
            float dx = pts[3 * i] - q[0], dy = pts[3 * i + 1] - q[1], dz = pts[3 * i + 2] - q[2], dd = dx * dx + dy * dy + dz * dz;
            if (dd < best) { best = dd; bi = i; }
        }
        got = sf_kdtree_nearest(&t, q, &d2);
        CHECK(got == bi);   /* the smallest index among equals, as brute force */
        CHECK(d2 == best);
    }
    sf_kdtree_free(&t);
}

static void test_templates(void)
{
    sf_body_template animal;
    int genus = -1, x = -1, v;
    sf_mesh rest;
    double dmax = 0;
    CHECK(human.mesh.n_vertices >= 30000 && human.mesh.n_vertices <= 60000);
    CHECK(sf_mesh_check_closed_manifold(&ctx, &human.mesh, &genus) == SF_OK);
    CHECK(genus == 0);
    CHECK(sf_mesh_self_intersections(&ctx, &human.mesh, 10, &x) == SF_OK && x == 0);
    CHECK(sf_body_n_joints(SF_BODY_HUMAN) >= 15 && sf_body_n_joints(SF_BODY_HUMAN) <= 25);
    CHECK(sf_body_n_joints(SF_BODY_ANIMAL) >= 15 && sf_body_n_joints(SF_BODY_ANIMAL) <= 25);
    /* the template identity in the rest pose is the template itself */
    memset(&rest, 0, sizeof rest);
    CHECK(sf_body_build(&ctx, &human, NULL, NULL, &rest) == SF_OK);
    for (v = 0; v < rest.n_vertices; v++) { double d = sf__dist3f(rest.positions + 3 * v, human.mesh.positions + 3 * v); if (d > dmax) dmax = d; }
    CHECK(dmax < 1e-5);   /* meters: float rounding of the bone-frame round trip */
    for (v = 0; v < human.mesh.n_vertices; v += 997) {
        float s = 0;
        int q;
        for (q = 0; q < 4; q++) s += human.weight[4 * v + q];
        CHECK_NEAR(s, 1.0f, 1e-5f);
    }
    sf_mesh_free(&rest);
    CHECK(sf_body_template_build(&ctx, SF_BODY_ANIMAL, NULL, &animal) == SF_OK);
    CHECK(animal.mesh.n_vertices >= 30000 && animal.mesh.n_vertices <= 60000);
    CHECK(sf_mesh_check_closed_manifold(&ctx, &animal.mesh, &genus) == SF_OK && genus == 0);
    CHECK(sf_mesh_self_intersections(&ctx, &animal.mesh, 10, &x) == SF_OK && x == 0);
    sf_body_template_free(&animal);
}

static void test_self_intersections(void)
{
    sf_mesh a, b;
    const float c0[3] = {0, 0, 0}, c1[3] = {0.5f, 0, 0}, c2[3] = {3, 0, 0};
    int x = -1;
    memset(&a, 0, sizeof a); memset(&b, 0, sizeof b);
    CHECK(make_sphere(&ctx, &a, 12, 16, 1, c0));
    CHECK(make_sphere(&ctx, &b, 12, 16, 1, c1));
    CHECK(mesh_append(&ctx, &a, &b));   /* two overlapping spheres cross */
    CHECK(sf_mesh_self_intersections(&ctx, &a, 5, &x) == SF_OK && x == 5);
    sf_mesh_free(&a); sf_mesh_free(&b);
    CHECK(make_sphere(&ctx, &a, 12, 16, 1, c0));
    CHECK(make_sphere(&ctx, &b, 12, 16, 1, c2));
    CHECK(mesh_append(&ctx, &a, &b));   /* two apart do not */
    CHECK(sf_mesh_self_intersections(&ctx, &a, 5, &x) == SF_OK && x == 0);
    sf_mesh_free(&a); sf_mesh_free(&b);
}

static void rest_point(const sf_mesh *rest, int32_t face, const float *bary, float p[3]) { sf__locs_point(rest, face, bary, p); }

static void test_pairs(void)
{
    sf_match_pair_options o;
    sf_match_pair P, Q;
    int v, good = 0, n = 0, genus = -1, x;
    double edge;
    memset(&o, 0, sizeof o);
    o.n_vertices = 2000; o.split = SF_FLOW_SPLIT_TEST; o.seed = 7;
    CHECK(sf_match_pair_generate(&ctx, &human, &o, 0, &P) == SF_OK);
    CHECK(P.identity[0] != P.identity[1]);
    CHECK(sf_match_split_of(7, SF_BODY_HUMAN, P.identity[0]) == SF_FLOW_SPLIT_TEST);
    CHECK(sf_match_split_of(7, SF_BODY_HUMAN, P.pose[1]) == SF_FLOW_SPLIT_TEST);
    CHECK(sf_mesh_check_closed_manifold(&ctx, &P.x, &genus) == SF_OK && genus == 0);
    CHECK(sf_mesh_check_closed_manifold(&ctx, &P.y, &genus) == SF_OK && genus == 0);
    /* exactness: X's vertex and its true Y vertex name (nearly) one template point; in the
       template's rest pose they are at most about one Y edge apart */
    edge = sf_mesh_mean_edge_length(&ctx, &P.y) * (sqrt(sf_mesh_area(&human.mesh)) / sqrt(sf_mesh_area(&P.y)));
    for (v = 0; v < P.x.n_vertices; v++) {
        float a[3], b[3];
        int y = P.gt_xy[v];
        CHECK(y >= 0 && y < P.y.n_vertices);
        rest_point(&human.mesh, P.x_locs.face[v], P.x_locs.bary + 3 * v, a);
        rest_point(&human.mesh, P.y_locs.face[y], P.y_locs.bary + 3 * y, b);
        good += sf__dist3f(a, b) < 1.5 * edge;
        n++;
    }
    /* nearest on Y's surface, measured on the template: all but a few within 1.5 edges (the
       identities differ, so template and Y lengths differ a little) */
    CHECK(good >= n * 98 / 100);
    /* the posed shapes are free of self-intersections */
    CHECK(sf_mesh_self_intersections(&ctx, &P.x, 1, &x) == SF_OK && x == 0);
    /* determinism: the same seed gives the same pair, bit for bit */
    CHECK(sf_match_pair_generate(&ctx, &human, &o, 0, &Q) == SF_OK);
    CHECK(Q.x.n_vertices == P.x.n_vertices && Q.y.n_vertices == P.y.n_vertices);
    CHECK(memcmp(Q.y.positions, P.y.positions, sizeof(float) * 3 * (size_t)P.y.n_vertices) == 0);
    CHECK(memcmp(Q.gt_xy, P.gt_xy, sizeof(int32_t) * (size_t)P.x.n_vertices) == 0);
    sf_match_pair_free(&Q);
    {   /* the metrics of the ground truth itself: error 0, AUC 1 */
        sf_match_eval e;
        CHECK(sf_match_evaluate(&ctx, &P.x, &P.y, P.gt_xy, P.gt_xy, P.gt_yx, NULL, &e, NULL) == SF_OK);
        CHECK(e.mean_error == 0 && e.auc == 1);
        CHECK(e.cycle_error < 0.05);   /* gt_yx o gt_xy returns near x: measured 0.01 */
    }
    sf_match_pair_free(&P);
}

static void test_topo_partial(void)
{
    sf_match_pair_options o;
    sf_match_pair P;
    int genus = -1, i, shorter = 0, none = 0;
    int32_t a[400], b[400];
    double d0[400], d1[400];
    sf_rng rng;
    memset(&o, 0, sizeof o);
    o.n_vertices = 2000; o.split = SF_FLOW_SPLIT_TEST; o.seed = 3; o.topo = 1;
    /* pair 0 of this seed had two tubes that, each fine alone, shared an edge (in four faces):
       the whole glued mesh is now checked and such a bridge taken back */
    CHECK(sf_match_pair_generate(&ctx, &human, &o, 0, &P) == SF_OK);
    CHECK(P.bridges > 0 && sf_mesh_check_closed_manifold(&ctx, &P.y, &genus) == SF_OK && genus == P.bridges);
    sf_match_pair_free(&P);
    CHECK(sf_match_pair_generate(&ctx, &human, &o, 1, &P) == SF_OK);
    CHECK(P.bridges > 0);
    CHECK(P.y_clean.n_vertices == P.y.n_vertices);
    /* glued: still a closed manifold, one handle a bridge */
    CHECK(sf_mesh_check_closed_manifold(&ctx, &P.y, &genus) == SF_OK);
    CHECK(genus == P.bridges);
    /* some geodesics take the shortcut, none gets longer by more than float noise... a removed
       disk can lengthen a path a little (it must go around), so only shortening is asserted */
    sf_rng_seed(&rng, 1, 1);
    for (i = 0; i < 400; i++) { a[i] = (int32_t)sf_rng_below(&rng, (uint32_t)P.y.n_vertices); b[i] = (int32_t)sf_rng_below(&rng, (uint32_t)P.y.n_vertices); }
    CHECK(sf_mesh_geodesic_pairs(&ctx, &P.y_clean, a, b, 400, d0) == SF_OK);
    CHECK(sf_mesh_geodesic_pairs(&ctx, &P.y, a, b, 400, d1) == SF_OK);
    for (i = 0; i < 400; i++) shorter += d1[i] < 0.9 * d0[i];
    CHECK(shorter > 0);
    sf_match_pair_free(&P);
    o.topo = 0; o.partial = 1;
    CHECK(sf_match_pair_generate(&ctx, &human, &o, 2, &P) == SF_OK);
    for (i = 0; i < P.x.n_vertices; i++) none += P.gt_xy[i] < 0;
    CHECK(none > P.x.n_vertices / 5 && none < P.x.n_vertices * 4 / 5);   /* one view sees part of the body */
    CHECK(sf_mesh_check_closed_manifold(&ctx, &P.y, NULL) != SF_OK);   /* a range mesh has a boundary */
    CHECK(sf_match_check_input(&ctx, &P.y, "partial", 100) == SF_OK);  /* one piece */
    sf_match_pair_free(&P);
}

/* all-pairs distances by one Dijkstra a vertex, for the brute-force reference */
static void test_metrics(void)
{
    sf_mesh m;
    sf_graph g;
    int n, i, k, *gt = NULL, *cr = NULL;
    double *D, diam = 0, sum = 0, est;
    sf_rng rng;
    sf_match_eval e;
    memset(&m, 0, sizeof m);
    make_blob(&m, 14, 20);
    n = m.n_vertices;
    CHECK(sf_mesh_graph(&ctx, &m, &g) == SF_OK);
    D = (double *)malloc(sizeof(double) * (size_t)n * n);
    gt = (int *)calloc((size_t)n, sizeof(int));
    cr = (int *)calloc((size_t)n, sizeof(int));
    for (i = 0; i < n; i++) { int32_t s = i; CHECK(sf_dijkstra(&ctx, &g, &s, 1, D + (size_t)i * n, NULL) == SF_OK); }
    for (i = 0; i < n * n; i++) if (D[i] > diam) diam = D[i];
    CHECK(sf_mesh_geodesic_diameter(&ctx, &m, &est) == SF_OK);
    if (!(est > 0.97 * diam)) fprintf(stderr, "diameter %g of %g\n", est, diam);
    CHECK(est <= diam + 1e-12 && est > 0.97 * diam);   /* double sweeps: a lower bound, here within 3% */
    sf_rng_seed(&rng, 5, 0);
    for (i = 0; i < n; i++) { gt[i] = (int)sf_rng_below(&rng, (uint32_t)n); cr[i] = (int)sf_rng_below(&rng, (uint32_t)n); }
    gt[3] = -1;
    CHECK(sf_match_evaluate(&ctx, &m, &m, cr, gt, NULL, NULL, &e, NULL) == SF_OK);
    for (i = 0; i < n; i++) if (gt[i] >= 0) sum += D[(size_t)cr[i] * n + gt[i]];
    CHECK(e.n_evaluated == n - 1);
    CHECK_NEAR(e.mean_error, sum / (n - 1) / sqrt(sf_mesh_area(&m)), 1e-9);
    {   /* PCK against counting; AUC the curve's mean */
        int cnt = 0;
        double t = e.pck_t[40], auc = 0;
        for (i = 0; i < n; i++) if (gt[i] >= 0 && D[(size_t)cr[i] * n + gt[i]] <= t * e.diameter_y) cnt++;
        CHECK_NEAR(e.pck[40], (double)cnt / (n - 1), 1e-12);
        for (k = 0; k < e.n_pck; k++) auc += e.pck[k];
        CHECK_NEAR(e.auc, auc / e.n_pck, 1e-12);
    }
    /* a known shuffle: every vertex sent to its first neighbor costs that edge exactly */
    for (i = 0; i < n; i++) { gt[i] = i; cr[i] = g.adj[g.offsets[i]]; }
    sum = 0;
    for (i = 0; i < n; i++) sum += g.weights[g.offsets[i]];
    CHECK(sf_match_evaluate(&ctx, &m, &m, cr, gt, cr, NULL, &e, NULL) == SF_OK);
    CHECK_NEAR(e.mean_error, sum / n / sqrt(sf_mesh_area(&m)), 1e-9);
    /* the cycle x -> nb(x) -> nb(nb(x)) against the distance matrix */
    sum = 0;
    for (i = 0; i < n; i++) sum += D[(size_t)i * n + cr[cr[i]]];
    CHECK_NEAR(e.cycle_error, sum / n / sqrt(sf_mesh_area(&m)), 1e-9);
    for (i = 0; i < n; i++) cr[i] = i;
    CHECK(sf_match_evaluate(&ctx, &m, &m, cr, gt, cr, NULL, &e, NULL) == SF_OK);
    CHECK(e.mean_error == 0 && e.auc == 1 && e.cycle_error == 0);
    cr[0] = n;   /* out of range: an error, not a crash */
    CHECK(sf_match_evaluate(&ctx, &m, &m, cr, gt, NULL, NULL, &e, NULL) == SF_ERR_RANGE);
    free(D); free(gt); free(cr);
    sf_graph_free(&g);
    sf_mesh_free(&m);
}

/* eigenvalues of tests/fixtures/eigs_mesh.off from SciPy's eigsh (tools/gen_eigs_fixture.py) */
static void test_eigs_scipy(void)
{
    sf_mesh m;
    sf_laplacian L;
    double ref[64], val[64], *vec;
    int n = 0, i;
    FILE *f = fopen("tests/fixtures/eigs_scipy.txt", "r");
    CHECK(f != NULL);
    if (!f) return;
    while (n < 64 && fscanf(f, "%lf", &ref[n]) == 1) n++;
    fclose(f);
    CHECK(n >= 20);
    CHECK(sf_mesh_load(&ctx, "tests/fixtures/eigs_mesh.off", NULL, &m, NULL) == SF_OK);
    CHECK(sf_mesh_cotan_laplacian(&ctx, &m, &L) == SF_OK);
    vec = (double *)malloc(sizeof(double) * (size_t)m.n_vertices * n);
    {
        sf_eigen_options eo;
        eo.k = n; eo.tolerance = 0;
        CHECK(sf_laplacian_eigs(&ctx, &L, &eo, val, vec, NULL) == SF_OK);
    }
    CHECK(fabs(val[0]) < 1e-8);   /* the constants */
    /* relative 1e-7: both solve the same matrices to Lanczos tolerances well below that */
    for (i = 1; i < n; i++) CHECK_NEAR(val[i], ref[i], 1e-7 * ref[i]);
    {   /* M-orthonormal eigenvectors with small residuals */
        int a, b, v, j;
        double worst = 0;
        for (a = 0; a < 4; a++)
            for (b = 0; b < 4; b++) {
                double s = 0;
                for (v = 0; v < m.n_vertices; v++) s += vec[(size_t)v * n + a] * L.mass[v] * vec[(size_t)v * n + b];
                if (fabs(s - (a == b)) > worst) worst = fabs(s - (a == b));
            }
        CHECK(worst < 1e-8);
        worst = 0;
        for (v = 0; v < m.n_vertices; v++) {   /* || L phi_5 - lambda_5 M phi_5 || */
            double s = 0;
            for (j = L.offsets[v]; j < L.offsets[v + 1]; j++) s += L.values[j] * vec[(size_t)L.cols[j] * n + 5];
            s -= val[5] * L.mass[v] * vec[(size_t)v * n + 5];
            worst = fmax(worst, fabs(s));
        }
        CHECK(worst < 1e-6);
    }
    free(vec);
    sf_laplacian_free(&L);
    sf_mesh_free(&m);
}

static void test_rigid_spectral(void)
{
    sf_mesh x, y;
    sf_rng rng;
    float R[9], t[3] = {0.3f, -2, 1};
    int32_t *c = NULL, *gt = NULL;
    int v, k, exact = 0;
    sf_rigid_result rr;
    sf_match_eval e;
    memset(&x, 0, sizeof x);
    make_blob(&x, 30, 40);
    CHECK(sf_mesh_copy(&ctx, &x, &y) == SF_OK);
    sf_rng_seed(&rng, 9, 0);
    sf__random_rotation(&rng, R);
    for (v = 0; v < y.n_vertices; v++) {   /* Y = 2.5 R X + t: a rigid motion and a scale */
        float *p = y.positions + 3 * v, q[3];
        for (k = 0; k < 3; k++) q[k] = 2.5f * (R[3 * k] * p[0] + R[3 * k + 1] * p[1] + R[3 * k + 2] * p[2]) + t[k];
        memcpy(p, q, sizeof q);
    }
    c = (int32_t *)malloc(sizeof(int32_t) * (size_t)x.n_vertices);
    gt = (int32_t *)malloc(sizeof(int32_t) * (size_t)x.n_vertices);
    for (v = 0; v < x.n_vertices; v++) gt[v] = v;
    CHECK(sf_match_rigid(&ctx, &x, &y, NULL, &rr, c) == SF_OK);
    for (v = 0; v < x.n_vertices; v++) exact += c[v] == v;
    CHECK(exact == x.n_vertices);   /* the blob has no symmetry: every vertex found */
    CHECK(fabs(rr.scale - 2.5) < 1e-3);
    {   /* the four proper sign choices, by residual; the first is sf_match_rigid's answer */
        sf_rigid_result cand[4];
        int n = 0, i, a;
        CHECK(sf_match_rigid_candidates(&ctx, &x, &y, NULL, cand, &n) == SF_OK && n == 4);
        for (i = 0; i < n; i++) {
            const float *Q = cand[i].rotation;
            double det = Q[0] * (Q[4] * Q[8] - Q[5] * Q[7]) - Q[1] * (Q[3] * Q[8] - Q[5] * Q[6]) + Q[2] * (Q[3] * Q[7] - Q[4] * Q[6]);
            CHECK(fabs(det - 1) < 1e-4);   /* a rotation, never a reflection (float rounding) */
            if (i) CHECK(cand[i].residual >= cand[i - 1].residual && cand[i].sign_choice != cand[i - 1].sign_choice);
        }
        for (a = 0; a < 9; a++) CHECK(cand[0].rotation[a] == rr.rotation[a]);
        CHECK(cand[0].residual < 1e-3 && cand[1].residual > 10 * cand[0].residual);   /* exact fit vs a wrong frame */
    }
    {   /* spectral: intrinsic, so the same mesh moved matches well too */
        sf_spectral_options so;
        memset(&so, 0, sizeof so);
        so.zoomout = 1;
        so.zoom.k_end = 40;
        CHECK(sf_match_spectral(&ctx, &x, &y, &so, c) == SF_OK);
        CHECK(sf_match_evaluate(&ctx, &x, &y, c, gt, NULL, NULL, &e, NULL) == SF_OK);
        if (e.mean_error >= 0.02) fprintf(stderr, "spectral error %g\n", e.mean_error);
        CHECK(e.mean_error < 0.02);   /* measured ~0.002 (a few vertices off by an edge) */
    }
    free(c); free(gt);
    sf_mesh_free(&x); sf_mesh_free(&y);
}

static void test_bend(void)
{
    sf_mesh m, b;
    sf_bend_options bo;
    sf_bend_report br;
    sf_mesh_edges e;
    int i, moved = 0;
    double rel = 0;
    const float c0[3] = {0, 0, 0};
    memset(&m, 0, sizeof m);
    CHECK(make_sphere(&ctx, &m, 40, 24, 1, c0));
    for (i = 0; i < m.n_vertices; i++) { m.positions[3 * i] *= 0.25f; m.positions[3 * i + 1] *= 0.25f; m.positions[3 * i + 2] *= 2; }   /* a rod */
    memset(&bo, 0, sizeof bo);
    bo.angle_degrees = 45;
    CHECK(sf_mesh_bend_limb(&ctx, &m, &bo, &b, &br) == SF_OK);
    CHECK(b.n_vertices == m.n_vertices && b.n_faces == m.n_faces);
    CHECK(br.limb_vertices > m.n_vertices / 10);
    for (i = 0; i < m.n_vertices; i++) moved += sf__dist3f(m.positions + 3 * i, b.positions + 3 * i) > 0.05;
    CHECK(moved > m.n_vertices / 10);
    CHECK(sf_mesh_edges_build(&ctx, &m, &e) == SF_OK);
    for (i = 0; i < e.n_edges; i++) {   /* near-isometric: edge lengths barely change */
        int a = e.vertices[2 * i], c = e.vertices[2 * i + 1];
        double l0 = sf__dist3f(m.positions + 3 * a, m.positions + 3 * c), l1 = sf__dist3f(b.positions + 3 * a, b.positions + 3 * c);
        rel += fabs(l1 - l0) / l0;
    }
    CHECK(rel / e.n_edges < 0.03);   /* mean relative change: measured well below 1% */
    sf_mesh_edges_free(&e);
    sf_mesh_free(&m); sf_mesh_free(&b);
}

static void test_bad_input(void)
{
    int32_t out[4];
    sf_mesh m, two;
    const float c0[3] = {0, 0, 0}, c1[3] = {5, 0, 0};
    CHECK(sf_correspondence_parse(&ctx, "0\n1\n2\n", 6, "c.txt", 3, 3, 0, out) == SF_OK && out[2] == 2);
    CHECK(sf_correspondence_parse(&ctx, "0\n1\n", 4, "c.txt", 3, 3, 0, out) == SF_ERR_FORMAT);
    CHECK(strstr(ctx.message, "2 lines for 3") != NULL);
    CHECK(sf_correspondence_parse(&ctx, "0\n7\n2\n", 6, "c.txt", 3, 3, 0, out) == SF_ERR_RANGE);
    CHECK(strstr(ctx.message, "c.txt:2") != NULL);
    CHECK(sf_correspondence_parse(&ctx, "0\n-1\n2\n", 7, "c.txt", 3, 3, 0, out) == SF_ERR_RANGE);
    CHECK(sf_correspondence_parse(&ctx, "0\n-1\n2\n", 7, "c.txt", 3, 3, 1, out) == SF_OK && out[1] == -1);
    CHECK(sf_correspondence_parse(&ctx, "0\nx\n2\n", 6, "c.txt", 3, 3, 0, out) == SF_ERR_FORMAT);
    CHECK(sf_correspondence_parse(&ctx, "0\n1\n2\n3\n", 8, "c.txt", 3, 4, 0, out) == SF_ERR_FORMAT);
    memset(&m, 0, sizeof m); memset(&two, 0, sizeof two);
    CHECK(sf_match_check_input(&ctx, &m, "empty.off", 4) == SF_ERR_INVALID);
    CHECK(strstr(ctx.message, "empty.off") != NULL);
    CHECK(make_sphere(&ctx, &m, 6, 8, 1, c0));
    CHECK(sf_match_check_input(&ctx, &m, "small.off", 800) == SF_ERR_INVALID);
    CHECK(strstr(ctx.message, "fewer than the 800") != NULL);
    CHECK(make_sphere(&ctx, &two, 6, 8, 1, c1));
    CHECK(mesh_append(&ctx, &m, &two));
    CHECK(sf_match_check_input(&ctx, &m, "two.off", 4) == SF_ERR_INVALID);
    CHECK(strstr(ctx.message, "2 connected pieces") != NULL);
    m.positions[0] = NAN;
    CHECK(sf_match_check_input(&ctx, &m, "nan.off", 4) != SF_OK);
    sf_mesh_free(&m); sf_mesh_free(&two);
}


/* --- the matching system: model files, sf_match, invariance --------------------------------------- */
typedef struct { unsigned char *data; size_t size, cap; } membuf;
static int mem_write(void *user, const void *data, size_t size)
{
    membuf *b = (membuf *)user;
    if (b->size + size > b->cap) {
        size_t cap = (b->size + size) * 2;
        unsigned char *n = (unsigned char *)realloc(b->data, cap);
        if (!n) return 1;
        b->data = n; b->cap = cap;
    }
    memcpy(b->data + b->size, data, size);
    b->size += size;
    return 0;
}

static void tiny_model(sf_match_model *m, const sf_mesh *ref)
{
    sf_matchnet_options o;
    int counts[3] = {60, 20, 6};
    memset(&o, 0, sizeof o);
    o.widths[0] = 8; o.widths[1] = 8; o.widths[2] = 12; o.widths[3] = 16; o.widths[4] = 16; o.heads = 3; o.seed = 5;
    CHECK(sf_match_model_init(&ctx, m, &o, counts) == SF_OK);
    CHECK(sf_match_model_add_class(&ctx, m, "blob", ref) == SF_OK);
}

static void test_match_model_files(void)
{
    sf_mesh ref;
    sf_match_model m, back, half;
    membuf b32, b16, bad;
    sf_flow_model fm;
    int k, ok = 1;
    double worst = 0;
    memset(&ref, 0, sizeof ref);
    make_blob(&ref, 20, 30);
    tiny_model(&m, &ref);
    memset(&b32, 0, sizeof b32); memset(&b16, 0, sizeof b16); memset(&bad, 0, sizeof bad);
    CHECK(sf_match_model_save_to_func(&ctx, &m, 0, NULL, 0, mem_write, &b32) == SF_OK);
    CHECK(sf_match_model_save_to_func(&ctx, &m, 1, NULL, 0, mem_write, &b16) == SF_OK);
    CHECK(b16.size < b32.size * 0.75);   /* the parameters dominate; the reference stays float32 */
    CHECK(sf_match_model_load_memory(&ctx, b32.data, b32.size, "m32", 0, &back) == SF_OK);
    CHECK(back.net.params.count == m.net.params.count && back.n_classes == 1 && strcmp(back.class_name[0], "blob") == 0);
    CHECK(back.counts[0] == 60 && back.counts[2] == 6 && back.net.o.heads == 3 && back.net.o.widths[4] == 16);
    CHECK(sf__matchnet_count(&m.net.o) == (double)sf_params_num_values(&m.net.params));   /* the loader's closed form */
    {
        sf_matchnet_options ao = m.net.o;
        sf_matchnet an;
        ao.no_deformation = 1; ao.rotation = SF_ROTATION_AXIS_ANGLE; ao.n_levels = 2;
        CHECK(sf_matchnet_init(&ctx, &an, &ao) == SF_OK);
        CHECK(sf__matchnet_count(&an.o) == (double)sf_params_num_values(&an.params));
        sf_matchnet_free(&an);
        ao.no_deformation = 0;
        CHECK(sf_matchnet_init(&ctx, &an, &ao) == SF_OK);
        CHECK(sf__matchnet_count(&an.o) == (double)sf_params_num_values(&an.params));
        sf_matchnet_free(&an);
    }
    for (k = 0; k < m.net.params.count && k < back.net.params.count; k++)
        if (memcmp(m.net.params.tensors[k]->data, back.net.params.tensors[k]->data, sizeof(float) * m.net.params.tensors[k]->size)) ok = 0;
    CHECK(ok);   /* float32: bit for bit */
    CHECK(back.reference[0].n_vertices == m.reference[0].n_vertices &&
          memcmp(back.reference[0].faces, m.reference[0].faces, sizeof(int32_t) * 3 * (size_t)m.reference[0].n_faces) == 0);
    CHECK(sf_match_model_load_memory(&ctx, b16.data, b16.size, "m16", 1, &half) == SF_OK);
    for (k = 0; k < m.net.params.count && k < half.net.params.count; k++) {
        size_t i;
        for (i = 0; i < m.net.params.tensors[k]->size; i++) {
            float a = m.net.params.tensors[k]->data[i], h = half.net.params.tensors[k]->data[i];
            double e = fabs(a - h) / (fabs(a) + 6.2e-5);   /* half: 11 bits, subnormal below 6.1e-5 */
            if (e > worst) worst = e;
        }
    }
    CHECK(worst < 1.0 / 2048 + 1e-6);   /* round to nearest: half an ulp of 2^-10 */
    sf_match_model_free(&back); sf_match_model_free(&half);
    /* another kind of file, a truncated one, a missing tensor */
    CHECK(sf_flow_model_init(&ctx, &fm, SF_FLOW_F1_16, 0, SF_FFD_BSPLINE, NULL) == SF_OK);
    CHECK(sf_flow_model_save_to_func(&ctx, &fm, NULL, 0, mem_write, &bad) == SF_OK);
    sf_flow_model_free(&fm);
    CHECK(sf_match_model_load_memory(&ctx, bad.data, bad.size, "flow.safetensors", 0, &back) == SF_ERR_FORMAT);
    CHECK(strstr(ctx.message, "not a matching model") != NULL);
    CHECK(sf_match_model_load_memory(&ctx, b32.data, b32.size / 2, "cut", 0, &back) != SF_OK);
    {   /* a configuration the file does not hold: rename one tensor in the header */
        unsigned char *c = (unsigned char *)malloc(b32.size);
        char *hit;
        memcpy(c, b32.data, b32.size);
        hit = strstr((char *)c + 8, "assoc.dec0.bias");
        CHECK(hit != NULL);
        if (hit) hit[6] = 'X';
        CHECK(sf_match_model_load_memory(&ctx, c, b32.size, "renamed", 0, &back) == SF_ERR_FORMAT);
        CHECK(strstr(ctx.message, "assoc.dec0.bias") != NULL);
        free(c);
    }
    free(b32.data); free(b16.data); free(bad.data);
    sf_match_model_free(&m);
    sf_mesh_free(&ref);
}

/* sf_match is invariant to a rigid motion and a uniform scale of Y (pre-alignment + the
   normalization), and a mesh too small for the levels is clamped, not refused */
static void test_match_invariance(void)
{
    sf_mesh x, y, y2;
    sf_match_model m;
    sf_match_options o;
    sf_match_report rep, rep2;
    int32_t *c1, *c2;
    const float R[9] = {0.36f, 0.48f, -0.80f, -0.80f, 0.60f, 0.00f, 0.48f, 0.64f, 0.60f};   /* a proper rotation */
    int v, same = 0;
    memset(&x, 0, sizeof x); memset(&y, 0, sizeof y);
    make_blob(&x, 24, 36);
    make_blob(&y, 26, 33);
    for (v = 0; v < y.n_vertices; v++) y.positions[3 * v + 2] += 0.2f * y.positions[3 * v] * y.positions[3 * v];   /* bent */
    sf_mesh_compute_normals(&ctx, &y);
    tiny_model(&m, &x);
    CHECK(sf_mesh_copy(&ctx, &y, &y2) == SF_OK);
    for (v = 0; v < y.n_vertices; v++) {
        const float *p = y.positions + 3 * v;
        float *q = y2.positions + 3 * v, a = p[0], b = p[1], c = p[2];
        q[0] = 37 * (R[0] * a + R[1] * b + R[2] * c) + 100;
        q[1] = 37 * (R[3] * a + R[4] * b + R[5] * c) - 20;
        q[2] = 37 * (R[6] * a + R[7] * b + R[8] * c) + 3;
    }
    sf_mesh_compute_normals(&ctx, &y2);
    c1 = (int32_t *)malloc(sizeof(int32_t) * (size_t)x.n_vertices);
    c2 = (int32_t *)malloc(sizeof(int32_t) * (size_t)x.n_vertices);
    memset(&o, 0, sizeof o);
    o.finetune_epochs = -1;
    CHECK(sf_match(&ctx, &m, &x, &y, &o, c1, NULL, &rep) == SF_OK);
    CHECK(sf_match(&ctx, &m, &x, &y2, &o, c2, NULL, &rep2) == SF_OK);
    for (v = 0; v < x.n_vertices; v++) same += c1[v] == c2[v];
    /* the same map but for float rounding in the alignment (measured: all but a few vertices) */
    CHECK(same > 0.97 * x.n_vertices);
    CHECK_NEAR(rep2.scale_y * 37, rep.scale_y, 1e-3 * rep.scale_y);
    CHECK(rep.class_index == 0 && rep.clamped == 0);
    /* fine-tuning runs and lowers the pair's loss */
    o.finetune_epochs = 4;
    o.finetune_lr = 1e-3f;
    CHECK(sf_match(&ctx, &m, &x, &y, &o, c1, c2, &rep) == SF_OK);
    CHECK(rep.loss_after < rep.loss_before);
    for (v = 0; v < x.n_vertices; v++) CHECK(c1[v] >= 0 && c1[v] < y.n_vertices);
    /* the candidates: one class x four sign choices; the two best orientations raced when asked */
    CHECK(rep.candidates == 4);
    CHECK(rep.initial_losses[0] > 0 && rep.initial_losses[1] >= rep.initial_losses[0]);
    o.finetune_epochs = 20;
    o.race_ratio = 1e9f;   /* always race */
    CHECK(sf_match(&ctx, &m, &x, &y, &o, c1, NULL, &rep) == SF_OK);
    CHECK(rep.raced == 1 && rep.race_losses[0] > 0 && rep.race_losses[1] > 0);
    CHECK(rep.loss_after < rep.loss_before);   /* the winner's run went on and kept learning */
    o.race_ratio = -1;     /* never */
    CHECK(sf_match(&ctx, &m, &x, &y, &o, c2, NULL, &rep2) == SF_OK);
    CHECK(rep2.raced == 0);
    sf_match_model_free(&m);
    /* the default counts (800, 200, 50) on ~200-vertex meshes: clamped with the flag */
    {
        sf_matchnet_options no;
        memset(&no, 0, sizeof no);
        no.widths[0] = 8; no.widths[1] = 8; no.widths[2] = 8; no.widths[3] = 8; no.widths[4] = 8; no.heads = 2;
        sf_mesh sx, sy;
        memset(&sx, 0, sizeof sx); memset(&sy, 0, sizeof sy);
        make_blob(&sx, 12, 18);
        make_blob(&sy, 13, 16);
        CHECK(sf_match_model_init(&ctx, &m, &no, NULL) == SF_OK);
        o.finetune_epochs = -1;
        CHECK(sf_match(&ctx, &m, &sx, &sy, &o, c1, NULL, &rep) == SF_OK);
        CHECK(rep.clamped == 1 && rep.class_index == -1);
        sf_match_model_free(&m);
        sf_mesh_free(&sx); sf_mesh_free(&sy);
    }
    free(c1); free(c2);
    sf_mesh_free(&x); sf_mesh_free(&y); sf_mesh_free(&y2);
}

int main(void)
{
    sf_thread_pool *pool = sf_thread_pool_create(2);
    sf_context_set_thread_pool(&ctx, pool);
    RUN(test_kdtree);
    RUN(test_remesh);
    RUN(test_self_intersections);
    RUN(test_metrics);
    RUN(test_eigs_scipy);
    RUN(test_rigid_spectral);
    RUN(test_bend);
    RUN(test_bad_input);
    RUN(test_match_model_files);
    RUN(test_match_invariance);
    if (sf_body_template_build(&ctx, SF_BODY_HUMAN, NULL, &human) != SF_OK) { fprintf(stderr, "template: %s\n", ctx.message); return 1; }
    RUN(test_templates);
    RUN(test_pairs);
    RUN(test_topo_partial);
    sf_body_template_free(&human);
    sf_thread_pool_destroy(pool);
    sf_context_release(&ctx);
    TEST_MAIN_END();
}
