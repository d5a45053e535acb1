/* Shapes built in code for the tests and examples (no files needed). */
#ifndef SF_TEST_MESH_SHAPES_H
#define SF_TEST_MESH_SHAPES_H
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#if defined(__GNUC__) || defined(__clang__)
#define SFT_UNUSED __attribute__((unused))
#else
#define SFT_UNUSED
#endif

/* A UV sphere of radius r around c: (rings - 1) * segs + 2 vertices, closed and manifold. */
SFT_UNUSED static int make_sphere(sf_context *ctx, sf_mesh *m, int rings, int segs, float r, const float *c)
{
    int nv = (rings - 1) * segs + 2, nf = 2 * segs * (rings - 1), i, j, f = 0;
    if (sf_mesh_alloc(ctx, m, nv, nf, 0, 0) != SF_OK) return 0;
    m->positions[0] = c[0]; m->positions[1] = c[1]; m->positions[2] = c[2] + r;
    for (i = 1; i < rings; i++)
        for (j = 0; j < segs; j++) {
            double th = 3.14159265358979 * i / rings, ph = 2 * 3.14159265358979 * j / segs;
            float *p = m->positions + 3 * (1 + (i - 1) * segs + j);
            p[0] = c[0] + r * (float)(sin(th) * cos(ph));
            p[1] = c[1] + r * (float)(sin(th) * sin(ph));
            p[2] = c[2] + r * (float)cos(th);
        }
    m->positions[3 * (nv - 1)] = c[0]; m->positions[3 * (nv - 1) + 1] = c[1]; m->positions[3 * (nv - 1) + 2] = c[2] - r;
    for (j = 0; j < segs; j++) {                      /* caps */
        int a = 1 + j, b = 1 + (j + 1) % segs;
        int32_t *t = m->faces + 3 * f++;
        t[0] = 0; t[1] = a; t[2] = b;
        a = 1 + (rings - 2) * segs + j; b = 1 + (rings - 2) * segs + (j + 1) % segs;
        t = m->faces + 3 * f++;
        t[0] = nv - 1; t[1] = b; t[2] = a;
    }
    for (i = 0; i < rings - 2; i++)
        for (j = 0; j < segs; j++) {
            int a = 1 + i * segs + j, b = 1 + i * segs + (j + 1) % segs, cc = a + segs, d = b + segs;
            int32_t *t = m->faces + 3 * f++;
            t[0] = a; t[1] = cc; t[2] = b;
            t = m->faces + 3 * f++;
            t[0] = b; t[1] = cc; t[2] = d;
        }
    return f == nf;
}

/* Appends mesh b to mesh a (a new disconnected component). */
SFT_UNUSED static int mesh_append(sf_context *ctx, sf_mesh *a, const sf_mesh *b)
{
    sf_mesh m;
    int i;
    if (sf_mesh_alloc(ctx, &m, a->n_vertices + b->n_vertices, a->n_faces + b->n_faces, 0, 0) != SF_OK) return 0;
    memcpy(m.positions, a->positions, sizeof(float) * 3 * (size_t)a->n_vertices);
    memcpy(m.positions + 3 * a->n_vertices, b->positions, sizeof(float) * 3 * (size_t)b->n_vertices);
    memcpy(m.faces, a->faces, sizeof(int32_t) * 3 * (size_t)a->n_faces);
    for (i = 0; i < 3 * b->n_faces; i++) m.faces[3 * a->n_faces + i] = b->faces[i] + a->n_vertices;
    sf_mesh_free(a);
    *a = m;
    return 1;
}
/* distance from p to triangle abc, brute force through the closest point on the plane or edges */
SFT_UNUSED static double point_triangle_distance(const float *p, const float *a, const float *b, const float *c)
{
    double ab[3], ac[3], ap[3], n[3], nn, d, best = 1e30;
    int k, e;
    for (k = 0; k < 3; k++) { ab[k] = b[k] - a[k]; ac[k] = c[k] - a[k]; ap[k] = p[k] - a[k]; }
    n[0] = ab[1] * ac[2] - ab[2] * ac[1]; n[1] = ab[2] * ac[0] - ab[0] * ac[2]; n[2] = ab[0] * ac[1] - ab[1] * ac[0];
    nn = n[0] * n[0] + n[1] * n[1] + n[2] * n[2];
    if (nn > 0) {
        double t = (ap[0] * n[0] + ap[1] * n[1] + ap[2] * n[2]) / nn, q[3], v0[3], v1[3], v2[3], d00, d01, d11, d20, d21, den, u, w;
        for (k = 0; k < 3; k++) q[k] = p[k] - t * n[k];
        for (k = 0; k < 3; k++) { v0[k] = ab[k]; v1[k] = ac[k]; v2[k] = q[k] - a[k]; }
        d00 = v0[0] * v0[0] + v0[1] * v0[1] + v0[2] * v0[2]; d01 = v0[0] * v1[0] + v0[1] * v1[1] + v0[2] * v1[2];
        d11 = v1[0] * v1[0] + v1[1] * v1[1] + v1[2] * v1[2]; d20 = v2[0] * v0[0] + v2[1] * v0[1] + v2[2] * v0[2];
        d21 = v2[0] * v1[0] + v2[1] * v1[1] + v2[2] * v1[2]; den = d00 * d11 - d01 * d01;
        u = (d11 * d20 - d01 * d21) / den; w = (d00 * d21 - d01 * d20) / den;
        if (u >= 0 && w >= 0 && u + w <= 1) return fabs(t) * sqrt(nn);
    }
    for (e = 0; e < 3; e++) {          /* the nearest point of each edge */
        const float *s = e == 0 ? a : e == 1 ? b : c, *t2 = e == 0 ? b : e == 1 ? c : a;
        double dir[3], sp[3], len2 = 0, t = 0, x, dd = 0;
        for (k = 0; k < 3; k++) { dir[k] = t2[k] - s[k]; sp[k] = p[k] - s[k]; len2 += dir[k] * dir[k]; t += dir[k] * sp[k]; }
        t = len2 > 0 ? t / len2 : 0;
        if (t < 0) t = 0;
        if (t > 1) t = 1;
        for (k = 0; k < 3; k++) { x = sp[k] - t * dir[k]; dd += x * x; }
        if (dd < best) best = dd;
    }
    d = sqrt(best);
    return d;
}

SFT_UNUSED static double mesh_distance(const sf_mesh *m, const float *p)
{
    double best = 1e30;
    int f;
    for (f = 0; f < m->n_faces; f++) {
        const int32_t *F = m->faces + 3 * f;
        double d = point_triangle_distance(p, m->positions + 3 * F[0], m->positions + 3 * F[1], m->positions + 3 * F[2]);
        if (d < best) best = d;
    }
    return best;
}

#endif
