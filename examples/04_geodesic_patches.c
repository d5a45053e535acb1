/* 04_geodesic_patches: the patch hierarchy of the matching system on a shape built in code.
   A capsule-like "peanut" (a sphere squeezed in the middle) is sampled with farthest point
   sampling along its edges; each level keeps the first n centers and their Voronoi cells.
   Writes build/04_geodesic_patches.ply (vertices colored by their coarsest patch) and checks
   its own result: every vertex is in the cell of its geodesically nearest center.
       cc -std=c99 -O2 examples/04_geodesic_patches.c -lm -o patches && ./patches            */
#define SHAPEFLOW_IMPLEMENTATION
#include "../shapeflow.h"
#include <math.h>
#include <stdlib.h>
#include <string.h>
#include <stdio.h>

#define RINGS 40
#define SEGS 48

#include "example_shapes.h"

int main(void)
{
    sf_context ctx = {SF_OK, {0}, NULL, NULL, NULL, 0, NULL, NULL, 0, 0};
    sf_mesh m;
    sf_graph g;
    sf_patch_hierarchy h;
    sf_patch_options o;
    sf_mesh_save_options so;
    double *d, *best;
    int l, i, c, failures = 0;
    memset(&o, 0, sizeof o);
    o.n_levels = 3; o.counts[0] = 300; o.counts[1] = 60; o.counts[2] = 12; o.seed = 1;
    if (!make_peanut(&ctx, &m, RINGS, SEGS) || sf_mesh_graph(&ctx, &m, &g) != SF_OK || sf_patch_hierarchy_build(&ctx, &g, &o, &h) != SF_OK) {
        fprintf(stderr, "failed: %s\n", ctx.message);
        return 1;
    }
    printf("04_geodesic_patches: a peanut of %d vertices, %d triangles, area %.3f\n", m.n_vertices, m.n_faces, sf_mesh_area(&m));
    printf("  one farthest point sampling run from vertex %d; levels keep its first n centers\n", h.levels[1].centers[0]);
    for (l = 1; l < h.n_levels; l++)
        printf("  level %d: %3d patches, %4d patch-graph edges, %4d (fine, coarse) overlap pairs\n", l, h.levels[l].n_patches,
               h.levels[l].graph.offsets[h.levels[l].n_patches] / 2, h.levels[l].n_overlap);
    /* check: each vertex's patch is its nearest center (brute force, one Dijkstra per center) */
    d = (double *)malloc(sizeof(double) * (size_t)m.n_vertices);
    best = (double *)malloc(sizeof(double) * (size_t)m.n_vertices);
    for (l = 1; l < h.n_levels; l++) {
        int wrong = 0;
        for (i = 0; i < m.n_vertices; i++) best[i] = INFINITY;
        for (c = 0; c < h.levels[l].n_patches; c++) {
            sf_dijkstra(&ctx, &g, &h.levels[l].centers[c], 1, d, NULL);
            for (i = 0; i < m.n_vertices; i++) if (d[i] < best[i]) best[i] = d[i];
        }
        for (c = 0; c < h.levels[l].n_patches; c++) {
            sf_dijkstra(&ctx, &g, &h.levels[l].centers[c], 1, d, NULL);
            for (i = 0; i < m.n_vertices; i++)
                if (h.levels[l].patch_of_vertex[i] == c && d[i] != best[i]) wrong++;
        }
        printf("  level %d: %d vertices not in their nearest center's cell%s\n", l, wrong, wrong ? " (WRONG)" : "");
        failures += wrong;
    }
    /* the coarsest center distances: the two centers farthest apart sit at the two lobes */
    {
        int n3 = h.levels[3].n_patches, a = 0, b = 0;
        double far = 0;
        for (i = 0; i < n3; i++)
            for (c = 0; c < n3; c++)
                if (h.levels[3].center_dist[i * n3 + c] > far) { far = h.levels[3].center_dist[i * n3 + c]; a = i; b = c; }
        printf("  farthest coarse centers: %d and %d, %.3f apart along the surface (x = %.2f and %.2f)\n", a, b, far,
               m.positions[3 * h.levels[3].centers[a]], m.positions[3 * h.levels[3].centers[b]]);
        if (m.positions[3 * h.levels[3].centers[a]] * m.positions[3 * h.levels[3].centers[b]] >= 0) {
            printf("  WRONG: they should be on opposite lobes\n");
            failures++;
        }
    }
    m.colors = (unsigned char *)malloc(4 * (size_t)m.n_vertices);
    for (i = 0; i < m.n_vertices; i++) {
        unsigned p = (unsigned)h.levels[3].patch_of_vertex[i] * 2654435761u;
        m.colors[4 * i] = (unsigned char)(64 + (p >> 24) % 192);
        m.colors[4 * i + 1] = (unsigned char)(64 + (p >> 16) % 192);
        m.colors[4 * i + 2] = (unsigned char)(64 + (p >> 8) % 192);
        m.colors[4 * i + 3] = 255;
    }
    memset(&so, 0, sizeof so);
    if (sf_mesh_save(&ctx, "build/04_geodesic_patches.ply", &m, &so) == SF_OK)
        printf("  wrote build/04_geodesic_patches.ply (open it in MeshLab or Blender)\n");
    else { printf("  could not write the PLY: %s\n", ctx.message); failures++; }
    free(d); free(best);
    sf_patch_hierarchy_free(&h);
    sf_graph_free(&g);
    sf_mesh_free(&m);
    sf_context_release(&ctx);
    if (failures) { printf("FAILED\n"); return 1; }
    printf("ok\n");
    return 0;
}
