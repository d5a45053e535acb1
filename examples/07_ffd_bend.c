/* 07_ffd_bend: free-form deformation and flow fitting. A bar (a tube with caps, built in code)
   is bent into an arc by a flow on the 16^3 lattice of its shape cube: every lattice vertex
   gets the displacement of an analytic bend at its position. The FFD carries the bend to the
   mesh; then the flow is fitted back from the (rest, bent) vertex pairs alone, as the paper's
   Eq. 2 does for training pairs, and the refitted flow must bend the bar the same way again.
   Writes build/07_ffd_rest.ply, build/07_ffd_bent.ply, build/07_ffd_refit.ply, a picture of
   both (build/07_ffd_bend.png), and fails if the round trip is off by more than 0.01% of the cube.
       cc -std=c99 -O2 examples/07_ffd_bend.c -lm -o ffd_bend && ./ffd_bend                        */
#define SHAPEFLOW_IMPLEMENTATION
#include "../shapeflow.h"
#include <math.h>
#include <stdlib.h>
#include <stdio.h>
#include <string.h>

#define RES 16
#define BEND_RADIUS 2.0   /* the bar's axis becomes an arc of this radius */

/* A tube along x from -2 to 2 of radius 0.3, closed by two fans. */
static int make_bar(sf_context *ctx, sf_mesh *m, int rings, int segs)
{
    int nv = rings * segs + 2, nf = 2 * segs * (rings - 1) + 2 * segs, i, j, f = 0;
    if (sf_mesh_alloc(ctx, m, nv, nf, 0, 0) != SF_OK) return 0;
    for (i = 0; i < rings; i++)
        for (j = 0; j < segs; j++) {
            float *p = m->positions + 3 * (i * segs + j);
            double a = 2 * 3.14159265358979 * j / segs;
            p[0] = (float)(-2.0 + 4.0 * i / (rings - 1));
            p[1] = (float)(0.3 * cos(a));
            p[2] = (float)(0.3 * sin(a));
        }
    m->positions[3 * (nv - 2)] = -2; m->positions[3 * (nv - 1)] = 2;   /* cap centers, y = z = 0 */
    for (i = 0; i + 1 < rings; i++)
        for (j = 0; j < segs; j++) {
            int a = i * segs + j, b = i * segs + (j + 1) % segs;
            int32_t *t = m->faces + 3 * f;
            t[0] = a; t[1] = b; t[2] = a + segs;
            t[3] = b; t[4] = b + segs; t[5] = a + segs;
            f += 2;
        }
    for (j = 0; j < segs; j++) {
        int32_t *t = m->faces + 3 * f;
        t[0] = nv - 2; t[1] = (j + 1) % segs; t[2] = j;
        t[3] = nv - 1; t[4] = (rings - 1) * segs + j; t[5] = (rings - 1) * segs + (j + 1) % segs;
        f += 2;
    }
    return f == nf;
}

/* The bend: x runs along an arc of radius BEND_RADIUS - y, bending the bar upwards. */
static void bend(const float *p, float *q)
{
    double theta = p[0] / BEND_RADIUS, r = BEND_RADIUS - p[1];
    q[0] = (float)(r * sin(theta));
    q[1] = (float)(BEND_RADIUS - r * cos(theta));
    q[2] = p[2];
}

int main(void)
{
    sf_context ctx = {0};
    sf_mesh rest, bent, refit;
    sf_cube cube;
    sf_flow_field flow, fitted;
    sf_ffd_fit_options fo;
    sf_ffd_fit_report rep;
    double side, worst = 0, worst_analytic = 0, h;
    int i, k, ok = 1;
    if (!make_bar(&ctx, &rest, 81, 24)) { printf("out of memory\n"); return 1; }
    /* the cube around the bent shape too, so the lattice covers where the bar goes */
    {
        float both[12] = {-2, -0.3f, -0.3f, 2, 0.3f, 0.3f, 0, 0, 0, 0, 2.2f, 0};
        if (sf_shape_cube(&ctx, both, 4, 0, &cube) != SF_OK) { printf("%s\n", ctx.message); return 1; }
    }
    side = cube.hi[0] - cube.lo[0];
    h = side / RES;
    /* the authored flow: the bend's displacement sampled at every lattice vertex */
    if (sf_flow_field_alloc(&ctx, &flow, RES, &cube, SF_FFD_BSPLINE) != SF_OK) { printf("%s\n", ctx.message); return 1; }
    for (i = 0; i < RES * RES * RES; i++) {
        float v[3], w[3];
        v[0] = (float)(cube.lo[0] + (i / (RES * RES) + 0.5) * h);
        v[1] = (float)(cube.lo[1] + (i / RES % RES + 0.5) * h);
        v[2] = (float)(cube.lo[2] + (i % RES + 0.5) * h);
        bend(v, w);
        for (k = 0; k < 3; k++) flow.v[3 * i + k] = w[k] - v[k];
    }
    printf("07_ffd_bend: a bar of %d vertices, %d^3 %s lattice over a cube of side %.2f\n", rest.n_vertices, RES,
           sf_ffd_basis_name(flow.basis), side);
    if (sf_mesh_alloc(&ctx, &bent, rest.n_vertices, rest.n_faces, 0, 0) != SF_OK) return 1;
    memcpy(bent.positions, rest.positions, sizeof(float) * 3 * (size_t)rest.n_vertices);
    memcpy(bent.faces, rest.faces, sizeof(int32_t) * 3 * (size_t)rest.n_faces);
    if (sf_ffd_apply_mesh(&ctx, &flow, &bent) != SF_OK) { printf("%s\n", ctx.message); return 1; }
    for (i = 0; i < rest.n_vertices; i++) {
        float q[3];
        double d2 = 0;
        bend(rest.positions + 3 * i, q);
        for (k = 0; k < 3; k++) d2 += (q[k] - bent.positions[3 * i + k]) * (double)(q[k] - bent.positions[3 * i + k]);
        if (sqrt(d2) > worst_analytic) worst_analytic = sqrt(d2);
    }
    printf("  FFD bend vs the analytic bend: largest gap %.4f (%.2f%% of the cube)\n", worst_analytic, 100 * worst_analytic / side);
    /* fit the flow back from the vertex pairs only; a bent shape that some flow produces exactly
       is recovered to rounding when CG runs to a tight tolerance (the default stops earlier) */
    memset(&fo, 0, sizeof fo);
    fo.tolerance = 1e-8;
    fo.damping = -1;         /* none: the damping would bias the few-point vertices */
    if (sf_flow_field_alloc(&ctx, &fitted, RES, &cube, SF_FFD_BSPLINE) != SF_OK ||
        sf_ffd_fit(&ctx, &fitted, rest.positions, bent.positions, rest.n_vertices, &fo, &rep) != SF_OK) {
        printf("%s\n", ctx.message);
        return 1;
    }
    printf("  fitted from %d pairs: %d CG iterations, %d of %d lattice vertices touched, residual rms %.2e, max %.2e\n",
           rest.n_vertices, rep.iterations, rep.n_active, RES * RES * RES, rep.rms_residual, rep.max_residual);
    if (sf_mesh_alloc(&ctx, &refit, rest.n_vertices, rest.n_faces, 0, 0) != SF_OK) return 1;
    memcpy(refit.positions, rest.positions, sizeof(float) * 3 * (size_t)rest.n_vertices);
    memcpy(refit.faces, rest.faces, sizeof(int32_t) * 3 * (size_t)rest.n_faces);
    if (sf_ffd_apply_mesh(&ctx, &fitted, &refit) != SF_OK) { printf("%s\n", ctx.message); return 1; }
    for (i = 0; i < 3 * rest.n_vertices; i += 3) {
        double d2 = 0;
        for (k = 0; k < 3; k++) d2 += (refit.positions[i + k] - bent.positions[i + k]) * (double)(refit.positions[i + k] - bent.positions[i + k]);
        if (sqrt(d2) > worst) worst = sqrt(d2);
    }
    printf("  the refitted flow bends the bar to within %.2e of the original bend (%.1e of the cube side)\n", worst, worst / side);
    if (!(worst <= 1e-4 * side)) { printf("FAILED: the round trip is off by more than 0.01%% of the cube\n"); ok = 0; }
    if (sf_mesh_save(&ctx, "build/07_ffd_rest.ply", &rest, NULL) == SF_OK && sf_mesh_save(&ctx, "build/07_ffd_bent.ply", &bent, NULL) == SF_OK &&
        sf_mesh_save(&ctx, "build/07_ffd_refit.ply", &refit, NULL) == SF_OK)
        printf("  wrote build/07_ffd_rest.ply, build/07_ffd_bent.ply, build/07_ffd_refit.ply\n");
    {
        /* before and after side by side, framed alike by the lattice's cube */
        const sf_mesh *panels[2];
        sf_render_options ro;
        sf_image img;
        memset(&ro, 0, sizeof ro);
        ro.width = 480; ro.height = 360;
        ro.frame = &flow.cube;
        ro.grid_res = 4;
        panels[0] = &rest; panels[1] = &bent;
        if (sf_render_panels(&ctx, panels, 2, &ro, &img) == SF_OK) {
            if (sf_image_save_png(&ctx, "build/07_ffd_bend.png", &img) == SF_OK) printf("  wrote build/07_ffd_bend.png (rest | bent)\n");
            sf_image_free(&img);
        }
    }
    sf_mesh_free(&rest); sf_mesh_free(&bent); sf_mesh_free(&refit);
    sf_flow_field_free(&flow); sf_flow_field_free(&fitted);
    sf_context_release(&ctx);
    return ok ? 0 : 1;
}
