#define _POSIX_C_SOURCE 200809L
/* Pictures: the PNG writer (structure and CRCs here; pixel-exact decoding by independent readers
   in tests/test_cli.sh: Python's zlib and pngcheck), the rasterizer by properties (a sphere's disc
   against its analytic area, depth order, color interpolation, framing, points, panels), SVG
   plots, color maps and bad input. With --png-dir DIR it also writes PNG cases and their raw
   pixels for the independent readers. */
#define SHAPEFLOW_IMPLEMENTATION
#include "../shapeflow.h"
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include "sf_test.h"

static sf_context ctx;

static int buf_write(void *user, const void *data, size_t size)
{
    sft_buf *b = (sft_buf *)user;
    if (b->len + size > b->cap) {
        size_t cap = b->cap ? b->cap : 4096;
        unsigned char *p;
        while (cap < b->len + size) cap *= 2;
        p = (unsigned char *)realloc(b->p, cap);
        if (!p) return 1;
        b->p = p;
        b->cap = cap;
    }
    memcpy(b->p + b->len, data, size);
    b->len += size;
    return 0;
}

static int refusing_write(void *user, const void *data, size_t size) { (void)user; (void)data; (void)size; return 1; }

static uint32_t be32(const unsigned char *p) { return (uint32_t)p[0] << 24 | (uint32_t)p[1] << 16 | (uint32_t)p[2] << 8 | p[3]; }

/* an image with smooth parts, noise and flat runs: every filter and match length gets used */
static void test_image(unsigned char *px, int w, int h, int ch, uint64_t seed)
{
    sf_rng rng;
    int x, y, c;
    sf_rng_seed(&rng, seed, 0);
    for (y = 0; y < h; y++)
        for (x = 0; x < w; x++)
            for (c = 0; c < ch; c++) {
                unsigned char v;
                if (y < h / 3) v = (unsigned char)(x * 3 + y + c * 40);
                else if (y < 2 * h / 3) v = (unsigned char)sf_rng_below(&rng, 256);
                else v = (unsigned char)((x / 7) % 2 ? 200 : 30 + c);
                px[((size_t)y * w + x) * ch + c] = v;
            }
}

/* ------------------------------------------------------------------ PNG */
static void test_png_structure(void)
{
    static const int chans[3] = {1, 3, 4};
    uint32_t crc_t[256];
    int k;
    sf__crc_table(crc_t);
    CHECK((sf__crc_update(crc_t, 0xFFFFFFFFu, (const unsigned char *)"123456789", 9) ^ 0xFFFFFFFFu) == 0xCBF43926u);  /* the CRC-32 check value */
    for (k = 0; k < 3; k++) {
        int w = 97, h = 61, ch = chans[k];
        unsigned char *px = (unsigned char *)malloc((size_t)w * h * ch);
        sft_buf b;
        size_t pos = 8;
        int n_chunks = 0, ok = 1;
        memset(&b, 0, sizeof b);
        test_image(px, w, h, ch, (uint64_t)k);
        CHECK(sf_png_write_to_func(&ctx, buf_write, &b, w, h, ch, px, 0) == SF_OK);
        CHECK(b.len > 8 && memcmp(b.p, "\x89PNG\r\n\x1a\n", 8) == 0);
        /* chunks: IHDR first, IEND last, every CRC right */
        while (ok && pos + 12 <= b.len) {
            uint32_t n = be32(b.p + pos), crc;
            if (pos + 12 + n > b.len) { ok = 0; break; }
            crc = sf__crc_update(crc_t, 0xFFFFFFFFu, b.p + pos + 4, 4 + (size_t)n) ^ 0xFFFFFFFFu;
            CHECK(crc == be32(b.p + pos + 8 + n));
            if (n_chunks == 0) {
                CHECK(memcmp(b.p + pos + 4, "IHDR", 4) == 0 && n == 13);
                CHECK(be32(b.p + pos + 8) == (uint32_t)w && be32(b.p + pos + 12) == (uint32_t)h);
                CHECK(b.p[pos + 16] == 8 && b.p[pos + 17] == (ch == 1 ? 0 : ch == 3 ? 2 : 6));
            }
            if (memcmp(b.p + pos + 4, "IDAT", 4) == 0) {
                const unsigned char *z = b.p + pos + 8;
                CHECK(((z[0] << 8) | z[1]) % 31 == 0 && (z[0] & 15) == 8);   /* zlib header: deflate */
                CHECK((z[2] & 1) == 1 && ((z[2] >> 1) & 3) == 2);            /* BFINAL, dynamic codes (one block) */
                /* compressed: the smooth and flat thirds must shrink well below raw */
                CHECK(n < (uint32_t)((w * ch + 1) * h) * 3 / 4);
            }
            n_chunks++;
            pos += 12 + n;
        }
        CHECK(ok && pos == b.len && n_chunks == 3);
        CHECK(memcmp(b.p + b.len - 8, "IEND", 4) == 0);
        free(px);
        free(b.p);
    }
    /* bad input */
    {
        unsigned char px[12] = {0};
        sft_buf b;
        memset(&b, 0, sizeof b);
        CHECK(sf_png_write_to_func(&ctx, buf_write, &b, 0, 1, 3, px, 0) == SF_ERR_RANGE);
        CHECK(sf_png_write_to_func(&ctx, buf_write, &b, 16385, 1, 3, px, 0) == SF_ERR_RANGE);
        CHECK(sf_png_write_to_func(&ctx, buf_write, &b, 2, 2, 2, px, 0) == SF_ERR_INVALID);
        CHECK(sf_png_write_to_func(&ctx, buf_write, &b, 2, 2, 3, px, 3) == SF_ERR_INVALID);
        CHECK(sf_png_write_to_func(&ctx, buf_write, &b, 2, 2, 3, NULL, 0) == SF_ERR_INVALID);
        CHECK(b.len == 0);                         /* nothing was written for bad input */
        /* a writer that refuses: the PNG writer reports it */
        CHECK(sf_png_write_to_func(&ctx, refusing_write, NULL, 2, 2, 3, px, 0) == SF_ERR_IO);
        free(b.p);
    }
}

/* cases for the independent readers: NAME.png and NAME.raw (the pixels), NAME.txt (w h channels) */
static void write_png_cases(const char *dir)
{
    static const struct { const char *name; int w, h, ch; } cs[] = {
        {"gray", 64, 48, 1}, {"rgb", 97, 61, 3}, {"rgba", 33, 200, 4}, {"tiny", 1, 1, 3}, {"wide", 1500, 3, 3}, {"noise", 256, 256, 4}};
    int k;
    for (k = 0; k < (int)(sizeof cs / sizeof cs[0]); k++) {
        size_t n = (size_t)cs[k].w * cs[k].h * cs[k].ch;
        unsigned char *px = (unsigned char *)malloc(n);
        char path[512];
        FILE *f;
        test_image(px, cs[k].w, cs[k].h, cs[k].ch, 100 + (uint64_t)k);
        if (strcmp(cs[k].name, "noise") == 0) { size_t q; sf_rng r; sf_rng_seed(&r, 5, 5); for (q = 0; q < n; q++) px[q] = (unsigned char)sf_rng_below(&r, 256); }
        snprintf(path, sizeof path, "%s/%s.png", dir, cs[k].name);
        CHECK(sf_png_write(&ctx, path, cs[k].w, cs[k].h, cs[k].ch, px, 0) == SF_OK);
        snprintf(path, sizeof path, "%s/%s.raw", dir, cs[k].name);
        f = fopen(path, "wb");
        if (f) { fwrite(px, 1, n, f); fclose(f); }
        snprintf(path, sizeof path, "%s/%s.txt", dir, cs[k].name);
        f = fopen(path, "w");
        if (f) { fprintf(f, "%d %d %d\n", cs[k].w, cs[k].h, cs[k].ch); fclose(f); }
        free(px);
    }
}

/* ------------------------------------------------------------------ shapes */
static void uv_sphere(sf_mesh *m, int rings, int segs, float radius, const float center[3])
{
    int nv = (rings - 1) * segs + 2, nf = 2 * segs * (rings - 1), i, r, s, f = 0;
    sf_mesh_alloc(&ctx, m, nv, nf, 0, 0);
    for (i = 0; i < nv; i++) {
        double th = i == 0 ? 0 : i == nv - 1 ? 3.14159265358979 : 3.14159265358979 * ((i - 1) / segs + 1) / rings;
        double ph = i == 0 || i == nv - 1 ? 0 : 2 * 3.14159265358979 * ((i - 1) % segs) / segs;
        m->positions[3 * i] = center[0] + (float)(radius * sin(th) * cos(ph));
        m->positions[3 * i + 1] = center[1] + (float)(radius * cos(th));
        m->positions[3 * i + 2] = center[2] + (float)(radius * sin(th) * sin(ph));
    }
    for (s = 0; s < segs; s++) {
        int32_t *t = m->faces + 3 * f++;
        t[0] = 0; t[1] = 1 + s; t[2] = 1 + (s + 1) % segs;
        t = m->faces + 3 * f++;
        t[0] = nv - 1; t[1] = 1 + (rings - 2) * segs + (s + 1) % segs; t[2] = 1 + (rings - 2) * segs + s;
    }
    for (r = 0; r < rings - 2; r++)
        for (s = 0; s < segs; s++) {
            int a = 1 + r * segs + s, c = 1 + r * segs + (s + 1) % segs;
            int32_t *t = m->faces + 3 * f++;
            t[0] = a; t[1] = a + segs; t[2] = c;
            t = m->faces + 3 * f++;
            t[0] = c; t[1] = a + segs; t[2] = c + segs;
        }
}

static int is_bg(const sf_image *img, int x, int y)
{
    const unsigned char *p = img->pixels + 3 * ((size_t)y * img->width + x);
    return p[0] == 255 && p[1] == 255 && p[2] == 255;
}

/* ------------------------------------------------------------------ rasterizer */
static void test_render_sphere_disc(void)
{
    sf_mesh m;
    sf_render_options o;
    sf_image img;
    sf_cube frame = {{-1, -1, -1}, {1, 1, 1}};
    float c0[3] = {0, 0, 0};
    int x, y, persp;
    memset(&m, 0, sizeof m);
    uv_sphere(&m, 180, 360, 1.0f, c0);
    for (persp = 0; persp < 2; persp++) {
        double covered = 0, r_px, want, cx = 0, cy = 0;
        memset(&o, 0, sizeof o);
        o.width = 600; o.height = 600; o.supersample = 1;
        o.exact_view = 1; o.azimuth = 17; o.elevation = 33;
        o.frame = &frame;
        o.perspective = persp;
        CHECK(sf_render(&ctx, &m, &o, &img) == SF_OK);
        for (y = 0; y < img.height; y++)
            for (x = 0; x < img.width; x++)
                if (!is_bg(&img, x, y)) { covered++; cx += x + 0.5; cy += y + 0.5; }
        cx /= covered; cy /= covered;
        if (!persp) {
            /* orthographic: the frame's projected corners fill 88% of the picture; the sphere's
               radius is then known. The boundary pixels (2 pi r of them, 0.8% of the area at
               r ~ 170) are in or out about evenly, and the tessellation costs 0.01% */
            sf__view v;
            sf__view_setup(&ctx, &o, &frame, 600, 600, &v);
            r_px = v.scale;
            want = 3.14159265358979 * r_px * r_px;
            printf("  orthographic: disc %.0f px, analytic %.0f px (%+.2f%%), center (%.1f, %.1f)\n", covered, want, 100 * (covered / want - 1), cx, cy);
            CHECK(fabs(covered / want - 1) < 0.005);   /* measured 0.02%: the boundary pixels cancel on average */
        } else {
            /* perspective: the silhouette of a sphere at distance d seen by a pinhole is a disc of
               angular radius asin(1 / d); its projected area is pi (f tan(asin(1/d)))^2 */
            sf__view v;
            double d, f, t;
            sf__view_setup(&ctx, &o, &frame, 600, 600, &v);
            d = sqrt(v.eye[0] * v.eye[0] + v.eye[1] * v.eye[1] + v.eye[2] * v.eye[2]);
            f = v.scale;
            t = tan(asin(1.0 / d));
            want = 3.14159265358979 * f * t * f * t;
            printf("  perspective: disc %.0f px, analytic %.0f px (%+.2f%%)\n", covered, want, 100 * (covered / want - 1));
            CHECK(fabs(covered / want - 1) < 0.02);
        }
        CHECK(fabs(cx - 300) < 1.0 && fabs(cy - 300) < 1.0);   /* centered: the frame's center is the sphere's */
        sf_image_free(&img);
    }
    sf_mesh_free(&m);
}

/* two triangles facing the camera at two depths, in both orders of the face list */
static void test_render_depth_and_colors(void)
{
    int order;
    for (order = 0; order < 2; order++) {
        sf_mesh m;
        sf_render_options o;
        sf_image img;
        sf_cube frame = {{-1, -1, -1}, {1, 1, 1}};
        const unsigned char *p;
        int f;
        memset(&m, 0, sizeof m);
        sf_mesh_alloc(&ctx, &m, 6, 2, 0, 1);
        /* near triangle (z = 0.5, toward a camera on +z): red; far (z = -0.5): blue, larger */
        {
            float pos[18] = {-0.6f, -0.6f, 0.5f, 0.6f, -0.6f, 0.5f, 0.0f, 0.6f, 0.5f,
                             -0.9f, -0.9f, -0.5f, 0.9f, -0.9f, -0.5f, 0.0f, 0.9f, -0.5f};
            memcpy(m.positions, pos, sizeof pos);
        }
        for (f = 0; f < 6; f++) {
            m.colors[4 * f] = f < 3 ? 255 : 0; m.colors[4 * f + 1] = 0; m.colors[4 * f + 2] = f < 3 ? 0 : 255; m.colors[4 * f + 3] = 255;
        }
        m.faces[0] = order ? 3 : 0; m.faces[1] = order ? 4 : 1; m.faces[2] = order ? 5 : 2;
        m.faces[3] = order ? 0 : 3; m.faces[4] = order ? 1 : 4; m.faces[5] = order ? 2 : 5;
        memset(&o, 0, sizeof o);
        o.width = 200; o.height = 200; o.exact_view = 1; o.frame = &frame; o.shading = SF_SHADE_FLAT;
        CHECK(sf_render(&ctx, &m, &o, &img) == SF_OK);
        p = img.pixels + 3 * (100 * 200 + 100);                 /* the center: inside both */
        CHECK(p[0] > 100 && p[2] < 40);                          /* the near one is seen */
        p = img.pixels + 3 * (170 * 200 + 38);                   /* (-0.7, -0.8): only the far one covers it */
        CHECK(p[2] > 100 && p[0] < 40);
        sf_image_free(&img);
        /* color interpolation: one triangle red, green, blue at its corners; its centroid is an
           even mix, each corner region dominated by its color */
        m.n_faces = 1;
        m.faces[0] = 0; m.faces[1] = 1; m.faces[2] = 2;
        m.colors[0] = 255; m.colors[1] = 0; m.colors[2] = 0;
        m.colors[4] = 0; m.colors[5] = 255; m.colors[6] = 0;
        m.colors[8] = 0; m.colors[9] = 0; m.colors[10] = 255;
        CHECK(sf_render(&ctx, &m, &o, &img) == SF_OK);
        {
            sf__view v;
            float c[3] = {0.0f, -0.2f, 0.5f}, s[3];
            int r_, g_, b_;
            sf__view_setup(&ctx, &o, &frame, 200, 200, &v);
            sf__view_project(&v, c, s);
            p = img.pixels + 3 * ((size_t)(int)s[1] * 200 + (size_t)(int)s[0]);
            r_ = p[0]; g_ = p[1]; b_ = p[2];
            /* a third each, times one light factor: the channels agree within rounding and the
               pixel's offset from the exact centroid (< 1 pixel of a 60-pixel triangle: 3%) */
            CHECK(abs(r_ - g_) <= 8 && abs(g_ - b_) <= 8 && r_ > 40);
            c[0] = -0.5f; c[1] = -0.55f;
            sf__view_project(&v, c, s);
            p = img.pixels + 3 * ((size_t)(int)s[1] * 200 + (size_t)(int)s[0]);
            CHECK(p[0] > 3 * p[1] && p[0] > 3 * p[2]);
        }
        sf_image_free(&img);
        sf_mesh_free(&m);
    }
}

/* framing: from any direction the whole shape is in the picture and fills most of it */
static void test_render_framing_points_panels(void)
{
    sf_mesh m, pts;
    sf_render_options o;
    sf_image img, a, b;
    sf_cube frame;
    float c0[3] = {3, -2, 7};
    int k, x, y;
    sf_rng rng;
    memset(&m, 0, sizeof m);
    uv_sphere(&m, 40, 80, 2.5f, c0);
    for (k = 0; k < 3 * m.n_vertices; k += 3) m.positions[k] = c0[0] + 2.0f * (m.positions[k] - c0[0]);   /* an ellipsoid, off center */
    sf_rng_seed(&rng, 3, 0);
    for (k = 0; k < 6; k++) {
        int x0 = 1 << 30, x1 = -1, y0 = 1 << 30, y1 = -1;
        memset(&o, 0, sizeof o);
        o.width = 320; o.height = 240; o.supersample = 1; o.exact_view = 1;
        o.azimuth = 360.0f * sf_rng_uniform(&rng); o.elevation = 170.0f * sf_rng_uniform(&rng) - 85.0f;
        o.perspective = k & 1;
        CHECK(sf_render(&ctx, &m, &o, &img) == SF_OK);
        for (y = 0; y < img.height; y++)
            for (x = 0; x < img.width; x++)
                if (!is_bg(&img, x, y)) { if (x < x0) x0 = x; if (x > x1) x1 = x; if (y < y0) y0 = y; if (y > y1) y1 = y; }
        CHECK(x0 > 0 && y0 > 0 && x1 < img.width - 1 && y1 < img.height - 1);   /* nothing cut off */
        CHECK(x1 - x0 > img.width / 3 || y1 - y0 > img.height / 3);            /* and not lost in the middle */
        sf_image_free(&img);
    }
    /* points: the vertices as splats cover less than the surface but lie inside its silhouette */
    memset(&pts, 0, sizeof pts);
    sf_mesh_alloc(&ctx, &pts, m.n_vertices, 0, 0, 0);
    memcpy(pts.positions, m.positions, sizeof(float) * 3 * (size_t)m.n_vertices);
    memset(&o, 0, sizeof o);
    o.width = 200; o.height = 200;
    CHECK(sf_render(&ctx, &m, &o, &a) == SF_OK);
    CHECK(sf_render(&ctx, &pts, &o, &b) == SF_OK);
    {
        int cov_mesh = 0, cov_pts = 0, far_out = 0, dx, dy;
        for (y = 0; y < 200; y++)
            for (x = 0; x < 200; x++) {
                int near_mesh = 0;
                cov_mesh += !is_bg(&a, x, y);
                cov_pts += !is_bg(&b, x, y);
                if (is_bg(&b, x, y)) continue;
                /* a splat (radius 1.2 pixels, plus a pixel of antialiasing) sticks out of the
                   silhouette by at most 3 pixels */
                for (dy = -3; dy <= 3; dy++)
                    for (dx = -3; dx <= 3; dx++)
                        if (x + dx >= 0 && x + dx < 200 && y + dy >= 0 && y + dy < 200 && !is_bg(&a, x + dx, y + dy)) near_mesh = 1;
                far_out += !near_mesh;
            }
        CHECK(cov_pts > cov_mesh / 4 && cov_pts <= cov_mesh + cov_mesh / 5);
        CHECK(far_out == 0);
    }
    sf_image_free(&b);
    /* panels: two shapes side by side; the left panel is the single render with the same frame */
    {
        const sf_mesh *two[2];
        sf_image p2;
        two[0] = &m; two[1] = &pts;
        sf_mesh_bounds(&m, frame.lo, frame.hi);
        o.frame = &frame;
        sf_image_free(&a);
        CHECK(sf_render(&ctx, &m, &o, &a) == SF_OK);
        CHECK(sf_render_panels(&ctx, two, 2, &o, &p2) == SF_OK);
        CHECK(p2.width == 400 && p2.height == 200);
        for (y = 0; y < 200; y++) CHECK(memcmp(p2.pixels + (size_t)y * 400 * 3, a.pixels + (size_t)y * 200 * 3, 200 * 3) == 0);
        sf_image_free(&p2);
    }
    /* a grid and flow arrows draw something, and only where asked */
    {
        sf_flow_field f;
        sf_cube cube;
        size_t q, differ = 0;
        sf_image g;
        sf_mesh_bounds(&m, cube.lo, cube.hi);
        CHECK(sf_flow_field_alloc(&ctx, &f, 6, &cube, SF_FFD_BSPLINE) == SF_OK);
        for (q = 0; q < 6 * 6 * 6; q++) f.v[3 * q + 1] = 0.5f;
        o.grid_res = 6;
        o.flow = &f;
        CHECK(sf_render(&ctx, &m, &o, &g) == SF_OK);
        for (q = 0; q < (size_t)200 * 200 * 3; q++) differ += g.pixels[q] != a.pixels[q];
        CHECK(differ > 2000);
        sf_image_free(&g);
        sf_flow_field_free(&f);
    }
    sf_image_free(&a);
    /* bad input */
    {
        sf_mesh bad;
        memset(&o, 0, sizeof o);
        memset(&bad, 0, sizeof bad);
        CHECK(sf_render(&ctx, &bad, &o, &img) == SF_ERR_INVALID);
        o.width = 16385;
        CHECK(sf_render(&ctx, &m, &o, &img) == SF_ERR_RANGE);
        o.width = -3;
        CHECK(sf_render(&ctx, &m, &o, &img) == SF_ERR_RANGE);
        o.width = 100;
        m.positions[7] = NAN;
        CHECK(sf_render(&ctx, &m, &o, &img) == SF_ERR_INVALID && strstr(ctx.message, "NaN"));
        m.positions[7] = 0;
        m.faces[4] = m.n_vertices;
        CHECK(sf_render(&ctx, &m, &o, &img) == SF_ERR_RANGE);
        m.faces[4] = 0;
        o.elevation = 95; o.exact_view = 1;
        CHECK(sf_render(&ctx, &m, &o, &img) == SF_ERR_RANGE);
    }
    sf_mesh_free(&pts);
    sf_mesh_free(&m);
}

/* ------------------------------------------------------------------ SVG */
static void test_svg_plot(void)
{
    double x[50], y[50], y2[50];
    sf_plot_series se[2];
    sf_plot p;
    sft_buf b;
    int i, polylines = 0;
    const char *q;
    for (i = 0; i < 50; i++) { x[i] = i + 1; y[i] = 10.0 * exp(-0.1 * i); y2[i] = i == 20 ? NAN : 5.0 / (i + 1); }
    memset(se, 0, sizeof se);
    se[0].name = "loss <train>"; se[0].x = x; se[0].y = y; se[0].n = 50;
    se[1].name = "val & co"; se[1].x = x; se[1].y = y2; se[1].n = 50; se[1].dashed = 1;
    memset(&p, 0, sizeof p);
    p.title = "a \"title\""; p.xlabel = "step"; p.ylabel = "loss"; p.series = se; p.n_series = 2; p.logy = 1;
    memset(&b, 0, sizeof b);
    CHECK(sf_svg_plot_to_func(&ctx, &p, buf_write, &b) == SF_OK);
    buf_write(&b, "", 1);
    for (q = (const char *)b.p; (q = strstr(q, "<polyline")) != NULL; q++) polylines++;
    CHECK(polylines == 3);                        /* the NaN cuts the second series in two */
    CHECK(strstr((const char *)b.p, "loss &lt;train&gt;") && strstr((const char *)b.p, "val &amp; co") && strstr((const char *)b.p, "&quot;title&quot;"));
    CHECK(strstr((const char *)b.p, ">0.01<") && strstr((const char *)b.p, ">10<"));   /* log decades */
    free(b.p);
    /* bars */
    {
        const char *cats[3] = {"car", "shoe", "chair"}, *groups[2] = {"F1-16", "kNN"};
        double v[6] = {1.5, 2.5, 1.0, 3.0, 2.0, 2.2};
        int rects = 0;
        memset(&p, 0, sizeof p);
        p.categories = cats; p.n_categories = 3; p.groups = groups; p.n_groups = 2; p.values = v;
        memset(&b, 0, sizeof b);
        CHECK(sf_svg_plot_to_func(&ctx, &p, buf_write, &b) == SF_OK);
        buf_write(&b, "", 1);
        for (q = (const char *)b.p; (q = strstr(q, "<rect")) != NULL; q++) rects++;
        CHECK(rects == 1 + 1 + 6 + 1 + 2);        /* background, frame, bars, legend box and keys */
        free(b.p);
    }
    /* nothing to plot: a clear error */
    {
        double bad[3] = {NAN, -1, 0};
        se[0].y = bad; se[0].n = 3;
        memset(&p, 0, sizeof p);
        p.series = se; p.n_series = 1; p.logy = 1;
        memset(&b, 0, sizeof b);
        CHECK(sf_svg_plot_to_func(&ctx, &p, buf_write, &b) == SF_ERR_INVALID && strstr(ctx.message, "positive"));
        p.n_series = 0;
        CHECK(sf_svg_plot_to_func(&ctx, &p, buf_write, &b) == SF_ERR_INVALID);
        p.n_series = 1; p.width = 20000;
        CHECK(sf_svg_plot_to_func(&ctx, &p, buf_write, &b) == SF_ERR_RANGE);
        free(b.p);
    }
}

static void test_colormaps(void)
{
    unsigned char a[3], b[3];
    float lum_prev = -1;
    int i;
    sf_cube cube = {{0, 0, 0}, {1, 2, 4}};
    float p[3] = {1, 0, 2};
    sf_colormap_viridis(0.0f, a);
    CHECK(a[0] == 68 && a[1] == 1 && a[2] == 84);
    sf_colormap_viridis(1.0f, a);
    CHECK(a[0] == 253 && a[1] == 231 && a[2] == 37);
    for (i = 0; i <= 100; i++) {   /* viridis rises in lightness all the way */
        float lum;
        sf_colormap_viridis((float)i / 100.0f, a);
        lum = 0.2126f * a[0] + 0.7152f * a[1] + 0.0722f * a[2];
        CHECK(lum > lum_prev);
        lum_prev = lum;
    }
    sf_colormap_viridis(NAN, a);
    CHECK(a[0] == 128 && a[1] == 128);
    sf_colormap_xyz(p, &cube, a);
    CHECK(a[0] == 240 && a[1] == 40 && a[2] == 140);   /* u = (1, 0, 0.5) */
    p[0] = 0.99f;
    sf_colormap_xyz(p, &cube, b);
    CHECK(b[0] < a[0] && b[0] >= a[0] - 3);              /* smooth */
}

/* text and the color bar draw what they say, where they say */
static void test_text_and_colorbar(void)
{
    static const unsigned char ink[3] = {200, 10, 20};
    sf_image img;
    unsigned char top[3], bottom[3];
    int x, y, inked = 0, outside = 0;
    CHECK(sf_image_alloc(&ctx, &img, 120, 60, 3) == SF_OK);
    sf_image_text(&img, 10, 10, 2, "1.5e-3", ink);    /* 6 glyphs of 5 x 7 at scale 2, 12 pixels apart */
    for (y = 0; y < 60; y++)
        for (x = 0; x < 120; x++) {
            const unsigned char *p = img.pixels + 3 * ((size_t)y * 120 + x);
            int is_ink = p[0] == 200 && p[1] == 10 && p[2] == 20;
            inked += is_ink;
            if (is_ink && (x < 10 || x >= 10 + 6 * 12 || y < 10 || y >= 24)) outside++;
        }
    CHECK(inked > 6 * 20 && outside == 0);
    sf_image_free(&img);
    CHECK(sf_image_alloc(&ctx, &img, 100, 100, 3) == SF_OK);
    sf_image_colorbar(&img, 5, 10, 10, 80, 0.0f, 2.5f);
    sf_colormap_viridis(1.0f, top);
    sf_colormap_viridis(0.0f, bottom);
    CHECK(memcmp(img.pixels + 3 * (10 * 100 + 5), top, 3) == 0);      /* hi at the top */
    CHECK(memcmp(img.pixels + 3 * (89 * 100 + 14), bottom, 3) == 0);  /* lo at the bottom */
    sf_image_free(&img);
}

int main(int argc, char **argv)
{
    memset(&ctx, 0, sizeof ctx);
    if (argc == 3 && strcmp(argv[1], "--png-dir") == 0) {
        write_png_cases(argv[2]);
        sf_context_release(&ctx);
        return sft_case_failed;
    }
    RUN(test_png_structure);
    RUN(test_render_sphere_disc);
    RUN(test_render_depth_and_colors);
    RUN(test_render_framing_points_panels);
    RUN(test_svg_plot);
    RUN(test_colormaps);
    RUN(test_text_and_colorbar);
    sf_context_release(&ctx);
    TEST_MAIN_END();
}
