/* shapeflow render, shapeflow plot: pictures of shapes (PNG) and plots of logs and tables (SVG). */
#define _POSIX_C_SOURCE 200809L
#include "cli.h"
#include <stdlib.h>
#include <string.h>
#include <math.h>

/* Pictures of equal width one under the other (a grid from its rows); 0 on failure (reported). */
int cli_stack_images(sf_context *ctx, const sf_image *rows, int n, sf_image *out)
{
    int i, y = 0, H = 0;
    for (i = 0; i < n; i++) {
        if (rows[i].width != rows[0].width || rows[i].channels != 3)
            return sf_error(ctx, SF_ERR_INVALID, "stacking pictures: row %d is %d wide, row 0 %d", i, rows[i].width, rows[0].width), 0;
        H += rows[i].height;
    }
    if (sf_image_alloc(ctx, out, rows[0].width, H, 3) != SF_OK) return 0;
    for (i = 0; i < n; i++) {
        memcpy(out->pixels + (size_t)y * rows[0].width * 3, rows[i].pixels, (size_t)rows[i].width * rows[i].height * 3);
        y += rows[i].height;
    }
    return 1;
}

/* ------------------------------------------------------------------------------ render */
static const char *render_help =
    "usage: shapeflow render SHAPE [--beside SHAPE2 ...] [--colors FILE | --color-by xyz|normal]\n"
    "                        [--view AZ,EL] [--up y|z] [--size WxH] [--perspective] [--flat] [--points]\n"
    "                        [--grid R] [--flow FLOW.safetensors] [--supersample S] -o OUT.png [--json]\n"
    "\n"
    "Draws a mesh (or a point set: PLY/XYZ points, or --points) with the built-in rasterizer: smooth\n"
    "shading (--flat: per face), per-vertex colors from the file, antialiased (S x S samples a pixel,\n"
    "default 2), orthographic (--perspective: a 30-degree camera), framed from azimuth and elevation\n"
    "(degrees, default 35,20) about the up axis (default y).\n"
    "  --beside SHAPE2   more panels side by side, all framed alike (before / after)\n"
    "  --colors FILE     one line per vertex: 'r g b' (0..255), or one value (a viridis heat map with\n"
    "                    a legend bar)\n"
    "  --color-by xyz    colors from positions (as correspondence pictures do); normal: from normals\n"
    "  --grid R          the shape cube's outline and an R-grid on its back faces (a voxel lattice)\n"
    "  --flow FILE       arrows along a flow file's lattice displacements (and its cube as the frame)\n"
    "  --size WxH        per panel, default 800x600, each side at most 16384 in all\n"
    "  --json            {\"output\", \"width\", \"height\", \"panels\", \"ms\"} on stdout\n";

static int parse_size(const char *s, int *w, int *h)
{
    char *end;
    long a = strtol(s, &end, 10), b;
    if (end == s || (*end != 'x' && *end != 'X')) return 0;
    b = strtol(end + 1, &end, 10);
    if (*end || a < 1 || b < 1 || a > SF_IMAGE_MAX_SIDE || b > SF_IMAGE_MAX_SIDE) return 0;
    *w = (int)a;
    *h = (int)b;
    return 1;
}

/* per-vertex colors from a text file: 3 numbers a line (RGB) or 1 (values for a heat map) */
static int load_colors(sf_context *ctx, const char *path, sf_mesh *m, float *vmin, float *vmax, int *is_values)
{
    unsigned char *buf;
    size_t size, pos = 0;
    float *values = NULL;
    int v = 0, line = 1, kind = 0;
    if (sf_read_file(ctx, path, &buf, &size) != SF_OK) { fprintf(stderr, "shapeflow: %s\n", ctx->message); return 0; }
    values = (float *)malloc(sizeof(float) * (size_t)m->n_vertices);
    if (!m->colors) m->colors = (unsigned char *)malloc(4 * (size_t)m->n_vertices);
    if (!values || !m->colors) { free(buf); free(values); fprintf(stderr, "shapeflow: out of memory\n"); return 0; }
    while (pos < size) {
        char text[256];
        size_t k = 0;
        double x[4];
        int n = 0, c;
        char *p, *end;
        while (pos < size && buf[pos] != '\n' && k + 1 < sizeof text) text[k++] = (char)buf[pos++];
        while (pos < size && buf[pos] != '\n') pos++;
        pos++;
        text[k] = 0;
        for (p = text; n < 4;) {
            double d = strtod(p, &end);
            if (end == p) break;
            x[n++] = d;
            p = end;
        }
        while (*p == ' ' || *p == '\t' || *p == '\r') p++;
        if (n == 0 && *p == 0) { line++; continue; }   /* blank line */
        if ((n != 1 && n != 3) || *p || (kind && n != kind)) {
            fprintf(stderr, "shapeflow: %s:%d: expected %s per line\n", path, line, kind == 1 ? "one value" : kind == 3 ? "three colors" : "'r g b' or one value");
            free(buf); free(values); return 0;
        }
        kind = n;
        if (v >= m->n_vertices) { fprintf(stderr, "shapeflow: %s: more lines than the shape's %d vertices\n", path, m->n_vertices); free(buf); free(values); return 0; }
        for (c = 0; c < n; c++)
            if (!isfinite(x[c]) || (n == 3 && (x[c] < 0 || x[c] > 255))) {
                fprintf(stderr, "shapeflow: %s:%d: %s\n", path, line, n == 3 ? "a color outside 0..255" : "not a finite value");
                free(buf); free(values); return 0;
            }
        if (n == 3) { for (c = 0; c < 3; c++) m->colors[4 * (size_t)v + c] = (unsigned char)(x[c] + 0.5); m->colors[4 * (size_t)v + 3] = 255; }
        else values[v] = (float)x[0];
        v++;
        line++;
    }
    free(buf);
    if (v != m->n_vertices) { fprintf(stderr, "shapeflow: %s: %d lines for %d vertices\n", path, v, m->n_vertices); free(values); return 0; }
    *is_values = kind == 1;
    if (kind == 1) {
        int i;
        *vmin = *vmax = values[0];
        for (i = 1; i < v; i++) { if (values[i] < *vmin) *vmin = values[i]; if (values[i] > *vmax) *vmax = values[i]; }
        sf_mesh_color_by_values(ctx, m, values, *vmin, *vmax);
    }
    free(values);
    return 1;
}

int cmd_render(int argc, char **argv)
{
    sf_context ctx = {SF_OK, {0}, NULL, NULL, NULL, 0, NULL, NULL, 0, 0};
    const char *paths[8], *out = NULL, *colors = NULL, *color_by = NULL, *flow_path = NULL;
    int n_paths = 0, json = 0, i, k, is_values = 0;
    float vmin = 0, vmax = 0;
    sf_render_options o;
    sf_mesh meshes[8];
    const sf_mesh *list[8];
    sf_flow_field flow;
    sf_image img;
    double t0;
    memset(&o, 0, sizeof o);
    memset(meshes, 0, sizeof meshes);
    memset(&flow, 0, sizeof flow);
    for (i = 1; i < argc; i++) {
        if (is_help(argv[i])) { fputs(render_help, stdout); return EXIT_OK; }
        else if (strcmp(argv[i], "--json") == 0) json = 1;
        else if (strcmp(argv[i], "-o") == 0 && i + 1 < argc) out = argv[++i];
        else if (strcmp(argv[i], "--beside") == 0 && i + 1 < argc) { if (n_paths >= 8) return usage_error("render: at most %s panels", "8"); paths[n_paths++] = argv[++i]; }
        else if (strcmp(argv[i], "--colors") == 0 && i + 1 < argc) colors = argv[++i];
        else if (strcmp(argv[i], "--color-by") == 0 && i + 1 < argc) {
            color_by = argv[++i];
            if (strcmp(color_by, "xyz") != 0 && strcmp(color_by, "normal") != 0) return usage_error("render: --color-by '%s' (xyz or normal)", color_by);
        } else if (strcmp(argv[i], "--view") == 0 && i + 1 < argc) {
            char *end;
            o.azimuth = strtof(argv[++i], &end);
            if (*end != ',') return usage_error("render: bad --view '%s' (AZ,EL in degrees)", argv[i]);
            o.elevation = strtof(end + 1, &end);
            if (*end || !(o.elevation >= -90.0f && o.elevation <= 90.0f) || !isfinite(o.azimuth)) return usage_error("render: bad --view '%s' (elevation in -90..90)", argv[i]);
            o.exact_view = 1;
        } else if (strcmp(argv[i], "--up") == 0 && i + 1 < argc) {
            ++i;
            if (strcmp(argv[i], "y") == 0) o.up_axis = 0; else if (strcmp(argv[i], "z") == 0) o.up_axis = 1;
            else return usage_error("render: --up '%s' (y or z)", argv[i]);
        } else if (strcmp(argv[i], "--size") == 0 && i + 1 < argc) {
            if (!parse_size(argv[++i], &o.width, &o.height)) return usage_error("render: bad --size '%s' (WxH, 1..16384 each)", argv[i]);
        } else if (strcmp(argv[i], "--grid") == 0 && i + 1 < argc) {
            if ((o.grid_res = parse_count(argv[++i])) < 0 || o.grid_res > 256) return usage_error("render: bad --grid '%s' (1..256)", argv[i]);
        } else if (strcmp(argv[i], "--supersample") == 0 && i + 1 < argc) {
            if ((o.supersample = parse_count(argv[++i])) < 0 || o.supersample > 4) return usage_error("render: bad --supersample '%s' (1..4)", argv[i]);
        } else if (strcmp(argv[i], "--flow") == 0 && i + 1 < argc) flow_path = argv[++i];
        else if (strcmp(argv[i], "--perspective") == 0) o.perspective = 1;
        else if (strcmp(argv[i], "--flat") == 0) o.shading = SF_SHADE_FLAT;
        else if (strcmp(argv[i], "--points") == 0) o.point_cloud = 1;
        else if (argv[i][0] == '-' && argv[i][1]) return usage_error("render: unknown option '%s'", argv[i]);
        else {
            if (n_paths >= 8) return usage_error("render: at most %s panels", "8");
            /* the main shape goes first */
            memmove(paths + 1, paths, sizeof(paths[0]) * (size_t)n_paths);
            paths[0] = argv[i];
            n_paths++;
        }
    }
    if (n_paths == 0) return usage_error("render: no %s given", "SHAPE");
    if (!out) return usage_error("render: no output (%s OUT.png)", "-o");
    if (colors && color_by) return usage_error("render: %s and --color-by exclude each other", "--colors");
    for (k = 0; k < n_paths; k++) {
        if (sf_mesh_load(&ctx, paths[k], NULL, &meshes[k], NULL) != SF_OK) { fprintf(stderr, "shapeflow: %s\n", ctx.message); goto fail; }
        list[k] = &meshes[k];
        if (color_by && (strcmp(color_by, "xyz") == 0 ? sf_mesh_color_by_xyz(&ctx, &meshes[k], NULL) : sf_mesh_color_by_normal(&ctx, &meshes[k])) != SF_OK) {
            fprintf(stderr, "shapeflow: %s: %s\n", paths[k], ctx.message);
            goto fail;
        }
    }
    if (colors && !load_colors(&ctx, colors, &meshes[0], &vmin, &vmax, &is_values)) goto fail;
    if (flow_path) {
        if (sf_flow_field_load(&ctx, flow_path, &flow) != SF_OK) { fprintf(stderr, "shapeflow: %s\n", ctx.message); goto fail; }
        o.flow = &flow;
        o.frame = &flow.cube;
    }
    t0 = now_seconds();
    if (sf_render_panels(&ctx, list, n_paths, &o, &img) != SF_OK) { fprintf(stderr, "shapeflow: %s\n", ctx.message); goto fail; }
    if (is_values) sf_image_colorbar(&img, img.width - 110, img.height / 4, 18, img.height / 2, vmin, vmax);
    if (sf_image_save_png(&ctx, out, &img) != SF_OK) { fprintf(stderr, "shapeflow: %s\n", ctx.message); sf_image_free(&img); goto fail; }
    if (json) {
        printf("{\"output\":");
        json_string(stdout, out);
        printf(",\"width\":%d,\"height\":%d,\"panels\":%d,\"ms\":%.1f}\n", img.width, img.height, n_paths, 1e3 * (now_seconds() - t0));
    }
    sf_image_free(&img);
    for (k = 0; k < n_paths; k++) sf_mesh_free(&meshes[k]);
    sf_flow_field_free(&flow);
    sf_context_release(&ctx);
    return EXIT_OK;
fail:
    for (k = 0; k < n_paths; k++) sf_mesh_free(&meshes[k]);
    sf_flow_field_free(&flow);
    sf_context_release(&ctx);
    return EXIT_FAILED;
}

/* ------------------------------------------------------------------------------ plot */
static const char *plot_help =
    "usage: shapeflow plot LOG.jsonl|TABLE.csv [--x KEY] [--y KEY,KEY...] [--logy] [--logx] [--bars]\n"
    "                      [--title T] [--size WxH] -o OUT.svg\n"
    "\n"
    "Plots columns of a JSON-lines log (as sf_trainer writes: one object a line; a series takes the\n"
    "lines that have both its x and y keys) or of a CSV table (a header row of names) as an SVG\n"
    "line chart with axes, ticks and a legend. --x defaults to 'step' (JSON) or the first column\n"
    "(CSV); --y defaults to 'loss' (JSON) or every other column. --bars: a grouped bar chart of a\n"
    "CSV table, the first column naming the categories, one bar per --y column.\n";

#define PLOT_MAX_Y 8
typedef struct column { double *v; size_t n, cap; } column;
static int col_push(column *c, double v)
{
    if (c->n == c->cap) {
        size_t cap = c->cap ? 2 * c->cap : 256;
        double *nv = (double *)realloc(c->v, cap * sizeof(double));
        if (!nv) return 0;
        c->v = nv;
        c->cap = cap;
    }
    c->v[c->n++] = v;
    return 1;
}

/* the number after "key": on a JSON line (null and missing: not there) */
static int json_number(const char *line, const char *key, double *out)
{
    char pat[96];
    const char *p;
    char *end;
    snprintf(pat, sizeof pat, "\"%s\":", key);
    p = strstr(line, pat);
    if (!p) return 0;
    p += strlen(pat);
    while (*p == ' ') p++;
    *out = strtod(p, &end);
    return end != p;
}

static int split_list(char *s, const char **items, int max)
{
    int n = 0;
    char *p = s;
    while (p && *p && n < max) {
        char *c = strchr(p, ',');
        if (c) *c = 0;
        if (*p) items[n++] = p;
        p = c ? c + 1 : NULL;
    }
    return n;
}

int cmd_plot(int argc, char **argv)
{
    sf_context ctx = {SF_OK, {0}, NULL, NULL, NULL, 0, NULL, NULL, 0, 0};
    const char *in = NULL, *out = NULL, *xkey = NULL, *ykeys[PLOT_MAX_Y], *title = NULL;
    char ylist[512] = "", *names_store = NULL;
    int n_y = 0, logx = 0, logy = 0, bars = 0, i, k, csv, W = 0, H = 0, rc = EXIT_FAILED;
    unsigned char *buf = NULL;
    size_t size, pos;
    column xs[PLOT_MAX_Y], ys[PLOT_MAX_Y];
    sf_plot_series series[PLOT_MAX_Y];
    sf_plot plot;
    const char *cats[4096];
    double *vals = NULL;
    int n_cats = 0;
    memset(xs, 0, sizeof xs);
    memset(ys, 0, sizeof ys);
    for (i = 1; i < argc; i++) {
        if (is_help(argv[i])) { fputs(plot_help, stdout); return EXIT_OK; }
        else if (strcmp(argv[i], "-o") == 0 && i + 1 < argc) out = argv[++i];
        else if (strcmp(argv[i], "--x") == 0 && i + 1 < argc) xkey = argv[++i];
        else if (strcmp(argv[i], "--y") == 0 && i + 1 < argc) { snprintf(ylist, sizeof ylist, "%s", argv[++i]); }
        else if (strcmp(argv[i], "--title") == 0 && i + 1 < argc) title = argv[++i];
        else if (strcmp(argv[i], "--size") == 0 && i + 1 < argc) { if (!parse_size(argv[++i], &W, &H)) return usage_error("plot: bad --size '%s'", argv[i]); }
        else if (strcmp(argv[i], "--logy") == 0) logy = 1;
        else if (strcmp(argv[i], "--logx") == 0) logx = 1;
        else if (strcmp(argv[i], "--bars") == 0) bars = 1;
        else if (argv[i][0] == '-' && argv[i][1]) return usage_error("plot: unknown option '%s'", argv[i]);
        else if (!in) in = argv[i];
        else return usage_error("plot: one input only ('%s')", argv[i]);
    }
    if (!in) return usage_error("plot: no %s given", "LOG.jsonl or TABLE.csv");
    if (!out) return usage_error("plot: no output (%s OUT.svg)", "-o");
    {
        size_t l = strlen(in);
        csv = l > 4 && strcmp(in + l - 4, ".csv") == 0;
    }
    if (bars && !csv) return usage_error("plot: --bars needs a CSV table ('%s')", in);
    if (sf_read_file(&ctx, in, &buf, &size) != SF_OK) { fprintf(stderr, "shapeflow: %s\n", ctx.message); return EXIT_FAILED; }
    n_y = split_list(ylist, ykeys, PLOT_MAX_Y);
    if (!csv) {
        if (!xkey) xkey = "step";
        if (n_y == 0) { ykeys[0] = "loss"; n_y = 1; }
        for (pos = 0; pos < size;) {
            char line[4096];
            size_t q = 0;
            double x, y;
            while (pos < size && buf[pos] != '\n' && q + 1 < sizeof line) line[q++] = (char)buf[pos++];
            while (pos < size && buf[pos] != '\n') pos++;
            pos++;
            line[q] = 0;
            if (!json_number(line, xkey, &x)) continue;
            for (k = 0; k < n_y; k++)
                if (json_number(line, ykeys[k], &y) && (!col_push(&xs[k], x) || !col_push(&ys[k], y))) { fprintf(stderr, "shapeflow: out of memory\n"); goto done; }
        }
        for (k = 0; k < n_y; k++)
            if (ys[k].n == 0) { fprintf(stderr, "shapeflow: %s: no line has both '%s' and '%s'\n", in, xkey, ykeys[k]); goto done; }
    } else {
        /* CSV: header, then rows; a column is picked by its header name */
        char *text = (char *)malloc(size + 1), *line, *save = NULL;
        const char *names[64];
        int n_cols = 0, xcol = 0, ycol[PLOT_MAX_Y], row = 1;
        if (!text) { fprintf(stderr, "shapeflow: out of memory\n"); goto done; }
        memcpy(text, buf, size);
        text[size] = 0;
        names_store = text;
        line = strtok_r(text, "\n", &save);
        if (line) {
            char *c = line;
            while (c && n_cols < 64) {
                char *comma = strchr(c, ','), *e;
                if (comma) *comma = 0;
                e = c + strlen(c);
                while (e > c && (e[-1] == '\r' || e[-1] == ' ')) *--e = 0;
                while (*c == ' ') c++;
                names[n_cols++] = c;
                c = comma ? comma + 1 : NULL;
            }
        }
        if (n_cols < 2) { fprintf(stderr, "shapeflow: %s: a CSV table needs a header row with at least two columns\n", in); goto done; }
        if (xkey) {
            for (xcol = 0; xcol < n_cols && strcmp(names[xcol], xkey) != 0; xcol++) {}
            if (xcol == n_cols) { fprintf(stderr, "shapeflow: %s: no column '%s'\n", in, xkey); goto done; }
        }
        if (n_y == 0) for (k = 0; k < n_cols && n_y < PLOT_MAX_Y; k++) if (k != xcol) ykeys[n_y++] = names[k];
        for (k = 0; k < n_y; k++) {
            for (ycol[k] = 0; ycol[k] < n_cols && strcmp(names[ycol[k]], ykeys[k]) != 0; ycol[k]++) {}
            if (ycol[k] == n_cols) { fprintf(stderr, "shapeflow: %s: no column '%s'\n", in, ykeys[k]); goto done; }
        }
        while ((line = strtok_r(NULL, "\n", &save)) != NULL) {
            char *cells[64], *c = line;
            int n = 0;
            row++;
            while (c && n < 64) { char *comma = strchr(c, ','); if (comma) *comma = 0; while (*c == ' ') c++; cells[n++] = c; c = comma ? comma + 1 : NULL; }
            if (n == 1 && cells[0][0] == '\r') continue;
            if (n != n_cols) { fprintf(stderr, "shapeflow: %s:%d: %d cells, the header has %d\n", in, row, n, n_cols); goto done; }
            if (bars) {
                if (n_cats >= 4096) { fprintf(stderr, "shapeflow: %s: too many rows for a bar chart\n", in); goto done; }
                cats[n_cats++] = cells[xcol];
            }
            for (k = 0; k < n_y; k++) {
                char *end;
                double y = strtod(cells[ycol[k]], &end), x = bars ? (double)(n_cats - 1) : strtod(cells[xcol], NULL);
                if (end == cells[ycol[k]]) y = NAN;   /* an empty or text cell: a gap */
                if (!col_push(&xs[k], x) || !col_push(&ys[k], y)) { fprintf(stderr, "shapeflow: out of memory\n"); goto done; }
            }
        }
        if (ys[0].n == 0) { fprintf(stderr, "shapeflow: %s: no rows\n", in); goto done; }
        if (!xkey) xkey = names[xcol];
    }
    memset(&plot, 0, sizeof plot);
    plot.title = title;
    plot.xlabel = bars ? NULL : xkey;
    plot.ylabel = n_y == 1 ? ykeys[0] : NULL;
    plot.width = W;
    plot.height = H;
    plot.logx = logx;
    plot.logy = logy;
    if (bars) {
        vals = (double *)malloc(sizeof(double) * (size_t)n_cats * n_y);
        if (!vals) goto done;
        for (i = 0; i < n_cats; i++) for (k = 0; k < n_y; k++) vals[(size_t)i * n_y + k] = ys[k].v[i];
        plot.categories = cats;
        plot.n_categories = n_cats;
        plot.groups = ykeys;
        plot.n_groups = n_y;
        plot.values = vals;
    } else {
        for (k = 0; k < n_y; k++) {
            memset(&series[k], 0, sizeof series[k]);
            series[k].name = ykeys[k];
            series[k].x = xs[k].v;
            series[k].y = ys[k].v;
            series[k].n = (int)ys[k].n;
        }
        plot.series = series;
        plot.n_series = n_y;
    }
    if (sf_svg_plot(&ctx, out, &plot) != SF_OK) { fprintf(stderr, "shapeflow: %s: %s\n", in, ctx.message); goto done; }
    rc = EXIT_OK;
done:
    for (k = 0; k < PLOT_MAX_Y; k++) { free(xs[k].v); free(ys[k].v); }
    free(vals);
    free(names_store);
    free(buf);
    sf_context_release(&ctx);
    return rc;
}
