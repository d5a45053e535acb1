/* Shapes built in code for the examples (they need no files). */
#ifndef SF_EXAMPLE_SHAPES_H
#define SF_EXAMPLE_SHAPES_H
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

/* A "peanut": a UV sphere of rings x segs stretched along x and pinched at x = 0 (two lobes and
   a neck), closed, counter-clockwise outward. */
static int make_peanut(sf_context *ctx, sf_mesh *m, int rings, int segs)
{
    int nv = (rings - 1) * segs + 2, nf = 2 * segs * (rings - 1), i, j, f = 0;
    if (sf_mesh_alloc(ctx, m, nv, nf, 0, 0) != SF_OK) return 0;
    for (i = 0; i <= rings; i++) {
        double th = 3.14159265358979 * i / rings, x = 2.0 * cos(th);
        double r = sin(th) * (0.55 + 0.45 * fabs(cos(th)));        /* thinner in the middle */
        for (j = 0; j < (i == 0 || i == rings ? 1 : segs); j++) {
            double ph = 2 * 3.14159265358979 * j / segs;
            int v = i == 0 ? 0 : i == rings ? nv - 1 : 1 + (i - 1) * segs + j;
            m->positions[3 * v] = (float)x;
            m->positions[3 * v + 1] = (float)(r * cos(ph));
            m->positions[3 * v + 2] = (float)(r * sin(ph));
        }
    }
    for (j = 0; j < segs; j++) {
        int a = 1 + j, b = 1 + (j + 1) % segs, c = 1 + (rings - 2) * segs + j, d = 1 + (rings - 2) * segs + (j + 1) % segs;
        int32_t *t = m->faces + 3 * f++;
        t[0] = 0; t[1] = b; t[2] = a;
        t = m->faces + 3 * f++;
        t[0] = nv - 1; t[1] = c; t[2] = d;
    }
    for (i = 0; i < rings - 2; i++)
        for (j = 0; j < segs; j++) {
            int a = 1 + i * segs + j, b = 1 + i * segs + (j + 1) % segs;
            int32_t *t = m->faces + 3 * f++;
            t[0] = a; t[1] = b; t[2] = a + segs;
            t = m->faces + 3 * f++;
            t[0] = b; t[1] = b + segs; t[2] = a + segs;
        }
    return f == nf;
}
#endif
