/* 03_render: pictures with the header's own rasterizer, no GPU and no image library. Four
   procedural shapes (a car, a shoe, a chair, an airplane) in one row: smooth-shaded, colored by
   position, colored by normal, and as a point set of surface samples. The PNG is written twice:
   to a file, and through the _to_func writer into memory, as an engine without stdio would
   (the two must be the same bytes). Checks that every panel has drawn pixels and that the
   colorings differ. Writes build/03_render.png.
       cc -std=c99 -O2 examples/03_render.c -lm -o render && ./render                           */
#define SHAPEFLOW_IMPLEMENTATION
#include "../shapeflow.h"
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#define PANEL_W 320
#define PANEL_H 260

static int fail(const sf_context *ctx) { fprintf(stderr, "03_render: %s\n", ctx->message); return 1; }

/* an sf_write_fn that appends to a growing buffer */
typedef struct membuf { unsigned char *p; size_t len, cap; } membuf;
static int mem_write(void *user, const void *data, size_t size)
{
    membuf *m = (membuf *)user;
    if (m->len + size > m->cap) {
        size_t c = m->cap ? 2 * m->cap : 65536;
        unsigned char *p;
        while (c < m->len + size) c *= 2;
        if (!(p = (unsigned char *)realloc(m->p, c))) return 1;
        m->p = p;
        m->cap = c;
    }
    memcpy(m->p + m->len, data, size);
    m->len += size;
    return 0;
}

/* pixels of panel k that are not the white background */
static int drawn_pixels(const sf_image *img, int k)
{
    int x, y, n = 0;
    for (y = 0; y < img->height; y++)
        for (x = k * PANEL_W; x < (k + 1) * PANEL_W; x++) {
            const unsigned char *p = img->pixels + 3 * ((size_t)y * img->width + x);
            n += p[0] < 250 || p[1] < 250 || p[2] < 250;
        }
    return n;
}

int main(void)
{
    sf_context ctx = {SF_OK, {0}, NULL, NULL, NULL, 0, NULL, NULL, 0, 0};
    sf_mesh shapes[4], points;
    const sf_mesh *panels[4];
    sf_image rows[4], grid;
    sf_render_options ro;
    sf_surface_sample *samples;
    membuf png = {NULL, 0, 0};
    FILE *f;
    long file_size = -1;
    int c, k, ok = 1;
    memset(shapes, 0, sizeof shapes);
    memset(&points, 0, sizeof points);
    memset(rows, 0, sizeof rows);
    memset(&grid, 0, sizeof grid);
    for (c = 0; c < 4; c++) {             /* shape 0 of each category, as the flow dataset makes it */
        sf_shape_params p;
        if (sf_flow_base_shape(&ctx, 1, c, 0, &p) != SF_OK || sf_shape_build(&ctx, &p, &shapes[c], NULL) != SF_OK) return fail(&ctx);
    }

    /* row 0: smooth shading, one albedo; row 1: colored by position in the category cube (as the
       correspondence pictures are); row 2: by normal; row 3: 3,000 surface samples as points */
    memset(&ro, 0, sizeof ro);            /* zeroed options: 800 x 600, azimuth 35, elevation 20, 2x2 samples */
    ro.width = PANEL_W; ro.height = PANEL_H;
    for (c = 0; c < 4; c++) panels[c] = &shapes[c];
    if (sf_render_panels(&ctx, panels, 4, &ro, &rows[0]) != SF_OK) return fail(&ctx);
    for (c = 0; c < 4; c++)
        if (sf_mesh_color_by_xyz(&ctx, &shapes[c], NULL) != SF_OK) return fail(&ctx);
    if (sf_render_panels(&ctx, panels, 4, &ro, &rows[1]) != SF_OK) return fail(&ctx);
    for (c = 0; c < 4; c++)
        if (sf_mesh_color_by_normal(&ctx, &shapes[c]) != SF_OK) return fail(&ctx);
    if (sf_render_panels(&ctx, panels, 4, &ro, &rows[2]) != SF_OK) return fail(&ctx);
    {
        sf_mesh pts[4];
        const sf_mesh *pp[4];
        sf_rng rng;
        memset(pts, 0, sizeof pts);
        sf_rng_seed(&rng, 5, 0);
        if (!(samples = (sf_surface_sample *)malloc(sizeof *samples * 3000))) return 1;
        for (c = 0; c < 4; c++) {
            if (sf_mesh_sample_surface(&ctx, &shapes[c], 3000, &rng, samples) != SF_OK ||
                sf_mesh_alloc(&ctx, &pts[c], 3000, 0, 0, 0) != SF_OK) return fail(&ctx);
            for (k = 0; k < 3000; k++) memcpy(pts[c].positions + 3 * k, samples[k].point, sizeof samples[k].point);
            pp[c] = &pts[c];
        }
        ro.color[0] = 60; ro.color[1] = 110; ro.color[2] = 190;   /* an albedo for the points */
        if (sf_render_panels(&ctx, pp, 4, &ro, &rows[3]) != SF_OK) return fail(&ctx);
        for (c = 0; c < 4; c++) sf_mesh_free(&pts[c]);
        free(samples);
    }
    /* the four rows into one picture */
    if (sf_image_alloc(&ctx, &grid, 4 * PANEL_W, 4 * PANEL_H, 3) != SF_OK) return fail(&ctx);
    for (k = 0; k < 4; k++) memcpy(grid.pixels + (size_t)k * PANEL_H * grid.width * 3, rows[k].pixels, (size_t)rows[k].width * rows[k].height * 3);

    /* every panel drew something; the three colorings differ */
    for (k = 0; k < 4; k++)
        for (c = 0; c < 4; c++) {
            int n = drawn_pixels(&rows[k], c);
            if (n < PANEL_W * PANEL_H / 50) { fprintf(stderr, "03_render: row %d panel %d drew only %d pixels\n", k, c, n); ok = 0; }
        }
    if (!memcmp(rows[0].pixels, rows[1].pixels, (size_t)rows[0].width * rows[0].height * 3) ||
        !memcmp(rows[1].pixels, rows[2].pixels, (size_t)rows[1].width * rows[1].height * 3)) { fprintf(stderr, "03_render: the colorings did not change the picture\n"); ok = 0; }

    /* the same PNG to a file and into memory */
    if (sf_image_save_png(&ctx, "build/03_render.png", &grid) != SF_OK) return fail(&ctx);
    if (sf_image_png_to_func(&ctx, &grid, mem_write, &png) != SF_OK) return fail(&ctx);
    if ((f = fopen("build/03_render.png", "rb"))) {
        unsigned char *disk = (unsigned char *)malloc(png.len + 1);
        fseek(f, 0, SEEK_END);
        file_size = ftell(f);
        fseek(f, 0, SEEK_SET);
        if (!disk || file_size != (long)png.len || fread(disk, 1, png.len, f) != png.len || memcmp(disk, png.p, png.len) != 0) ok = 0;
        free(disk);
        fclose(f);
    } else ok = 0;
    if (!ok) fprintf(stderr, "03_render: a check failed (see above, or the file and memory PNGs differ)\n");
    printf("03_render: 4 shapes x 4 styles (%d x %d), PNG %ld bytes to build/03_render.png and the same %zu bytes into memory\n",
           grid.width, grid.height, file_size, png.len);
    free(png.p);
    for (k = 0; k < 4; k++) sf_image_free(&rows[k]);
    sf_image_free(&grid);
    for (c = 0; c < 4; c++) sf_mesh_free(&shapes[c]);
    sf_context_release(&ctx);
    return ok ? 0 : 1;
}
