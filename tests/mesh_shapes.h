/* Shapes built in code for the tests and examples (no files needed). */
#ifndef SF_TEST_MESH_SHAPES_H
#define SF_TEST_MESH_SHAPES_H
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
#endif
