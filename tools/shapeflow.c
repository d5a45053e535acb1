/* shapeflow: the command-line tool. Exit codes: 0 ok, 1 failed, 2 bad usage. */
#define _POSIX_C_SOURCE 199309L
#define SF_THREADS
#define SHAPEFLOW_IMPLEMENTATION   /* the header's code, unless -DSHAPEFLOW_IMPLEMENTATION_DONE (make links build/obj/shapeflow.o) */
#include "cli.h"
#include <float.h>
#include <math.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>
#ifdef __GLIBC__
#include <malloc.h>
#endif

int usage_error(const char *fmt, const char *arg)
{
    fprintf(stderr, "shapeflow: ");
    fprintf(stderr, fmt, arg);
    fprintf(stderr, " (see --help)\n");
    return EXIT_USAGE;
}

int fail_ctx(const sf_context *ctx)
{
    fprintf(stderr, "shapeflow: %s\n", ctx->message);
    return EXIT_FAILED;
}

int is_help(const char *s) { return strcmp(s, "--help") == 0 || strcmp(s, "-h") == 0; }

/* Parses a positive integer option value; -1 on error. */
int parse_count(const char *s)
{
    char *end;
    long v = strtol(s, &end, 10);
    if (!*s || *end || v < 1 || v > 1 << 20) return -1;
    return (int)v;
}

void json_string(FILE *f, const char *s)
{
    fputc('"', f);
    for (; *s; s++) {
        unsigned char c = (unsigned char)*s;
        if (c == '"' || c == '\\') fprintf(f, "\\%c", c);
        else if (c < 0x20) fprintf(f, "\\u%04x", c);
        else fputc(c, f);
    }
    fputc('"', f);
}

/* ------------------------------------------------------------------------------ ckpt info */
static const char *ckpt_help =
    "usage: shapeflow ckpt info FILE [--json]\n"
    "       shapeflow ckpt half FILE -o OUT\n"
    "\n"
    "info lists the tensors of a safetensors file (a shapeflow checkpoint or any other): name, dtype,\n"
    "shape and the sum of the values, then the metadata. The file is fully validated first.\n"
    "  --json   one JSON object: {\"file\", \"tensors\": [{\"name\", \"dtype\", \"shape\", \"sum\"}], \"metadata\"}\n"
    "half writes OUT with every float32 tensor as float16 (half the size; a model loads back as\n"
    "float32; values beyond 65504 become infinite and are refused), the other tensors and the\n"
    "metadata as they were. OUT is written atomically and must not be FILE.\n";

/* ckpt half: the tensors of st, float32 ones rounded to float16 */
typedef struct half_job { const sf_safetensors *st; uint16_t *h16; } half_job;
static sf_result half_produce(sf_context *ctx, sf_write_fn fn, void *fn_user, void *user)
{
    half_job *J = (half_job *)user;
    const sf_safetensors *st = J->st;
    sf_st_write_typed *items = (sf_st_write_typed *)calloc((size_t)st->n_tensors + 1, sizeof *items);
    int (*shapes)[SF_ST_MAX_DIMS] = (int (*)[SF_ST_MAX_DIMS])calloc((size_t)st->n_tensors + 1, sizeof *shapes);
    const char **meta = (const char **)calloc(2 * (size_t)st->n_meta + 2, sizeof *meta);
    size_t at = 0;
    int i, d;
    sf_result r;
    if (!items || !shapes || !meta) { free(items); free(shapes); free(meta); return sf_error(ctx, SF_ERR_NOMEM, "ckpt half: out of memory"); }
    for (i = 0; i < st->n_tensors; i++) {
        const sf_st_tensor *t = &st->tensors[i];
        items[i].name = t->name;
        items[i].ndim = t->ndim;
        for (d = 0; d < t->ndim; d++) shapes[i][d] = (int)t->shape[d];
        items[i].shape = shapes[i];
        if (t->dtype == SF_DTYPE_F32) {
            uint64_t q;
            for (q = 0; q < t->numel; q++) {
                float v;
                memcpy(&v, t->data + 4 * q, 4);   /* little-endian files on a little-endian host */
                J->h16[at + q] = sf_float_to_half(v);
                if (isfinite(v) && !isfinite(sf_half_to_float(J->h16[at + q]))) {
                    free(items); free(shapes); free(meta);
                    return sf_error(ctx, SF_ERR_RANGE, "ckpt half: tensor '%s' holds %g, beyond float16's range", t->name, (double)v);
                }
            }
            items[i].dtype = SF_DTYPE_F16;
            items[i].data = J->h16 + at;
            at += t->numel;
        } else {
            items[i].dtype = t->dtype;
            items[i].data = t->data;
        }
    }
    for (i = 0; i < st->n_meta; i++) { meta[2 * i] = st->meta_keys[i]; meta[2 * i + 1] = st->meta_values[i]; }
    r = sf_safetensors_write_typed_to_func(ctx, fn, fn_user, items, st->n_tensors, meta, st->n_meta);
    free(items); free(shapes); free(meta);
    return r;
}

static int cmd_ckpt_half(int argc, char **argv)
{
    const char *in = NULL, *out = NULL;
    sf_context ctx = {SF_OK, {0}, NULL, NULL, NULL, 0, NULL, NULL, 0, 0};
    sf_safetensors st;
    half_job J;
    uint64_t n16 = 0;
    int i, rc = EXIT_FAILED;
    for (i = 2; i < argc; i++) {
        if (is_help(argv[i])) { fputs(ckpt_help, stdout); return EXIT_OK; }
        else if (strcmp(argv[i], "-o") == 0 && i + 1 < argc) out = argv[++i];
        else if (argv[i][0] == '-') return usage_error("ckpt half: unknown option '%s'", argv[i]);
        else if (!in) in = argv[i];
        else return usage_error("ckpt half: more than one file ('%s')", argv[i]);
    }
    if (!in || !out) return usage_error("ckpt half: %s", "FILE and -o OUT are needed");
    if (strcmp(in, out) == 0) return usage_error("ckpt half: OUT must not be FILE ('%s'): write elsewhere, then move it", out);
    if (sf_safetensors_load_file(&ctx, in, &st) != SF_OK) return fail_ctx(&ctx);
    for (i = 0; i < st.n_tensors; i++) if (st.tensors[i].dtype == SF_DTYPE_F32) n16 += st.tensors[i].numel;
    J.st = &st;
    J.h16 = (uint16_t *)malloc(sizeof(uint16_t) * (size_t)(n16 ? n16 : 1));
    if (!J.h16) { fprintf(stderr, "shapeflow: ckpt half: out of memory\n"); sf_safetensors_free(&st); return EXIT_FAILED; }
    if (sf_write_file_atomic(&ctx, out, half_produce, &J) != SF_OK) rc = fail_ctx(&ctx);
    else { fprintf(stderr, "ckpt half: %s -> %s: %llu float32 values now float16\n", in, out, (unsigned long long)n16); rc = EXIT_OK; }
    free(J.h16);
    sf_safetensors_free(&st);
    return rc;
}

static int cmd_ckpt(int argc, char **argv)
{
    const char *path = NULL;
    int json = 0, i;
    sf_context ctx = {SF_OK, {0}, NULL, NULL, NULL, 0, NULL, NULL, 0, 0};
    sf_safetensors st;
    if (argc < 2 || is_help(argv[1])) { fputs(ckpt_help, argc < 2 ? stderr : stdout); return argc < 2 ? EXIT_USAGE : EXIT_OK; }
    if (strcmp(argv[1], "half") == 0) return cmd_ckpt_half(argc, argv);
    if (strcmp(argv[1], "info") != 0) return usage_error("ckpt: unknown action '%s'", argv[1]);
    for (i = 2; i < argc; i++) {
        if (is_help(argv[i])) { fputs(ckpt_help, stdout); return EXIT_OK; }
        else if (strcmp(argv[i], "--json") == 0) json = 1;
        else if (argv[i][0] == '-') return usage_error("ckpt info: unknown option '%s'", argv[i]);
        else if (!path) path = argv[i];
        else return usage_error("ckpt info: more than one file ('%s')", argv[i]);
    }
    if (!path) return usage_error("ckpt info: %s", "no FILE given");
    if (sf_safetensors_load_file(&ctx, path, &st) != SF_OK) {
        fprintf(stderr, "shapeflow: %s\n", ctx.message);
        return EXIT_FAILED;
    }
    if (json) printf("{\"file\":"), json_string(stdout, path), printf(",\"tensors\":[");
    else printf("%s: %d tensors, %d metadata entries\n", path, st.n_tensors, st.n_meta);
    for (i = 0; i < st.n_tensors; i++) {
        const sf_st_tensor *t = &st.tensors[i];
        float *v = (float *)malloc(sizeof(float) * (size_t)(t->numel ? t->numel : 1));
        double sum = 0;
        char shape[256];
        size_t len = 0, q;
        int d;
        if (!v) { fprintf(stderr, "shapeflow: %s: out of memory for tensor '%s'\n", path, t->name); sf_safetensors_free(&st); return EXIT_FAILED; }
        sf_safetensors_read_f32(&ctx, t, v, (size_t)t->numel);
        for (q = 0; q < t->numel; q++) sum += v[q];
        free(v);
        shape[0] = 0;
        for (d = 0; d < t->ndim && len < sizeof shape - 24; d++)
            len += (size_t)snprintf(shape + len, sizeof shape - len, d ? ",%lld" : "%lld", (long long)t->shape[d]);
        if (json) {
            printf("%s{\"name\":", i ? "," : "");
            json_string(stdout, t->name);
            printf(",\"dtype\":\"%s\",\"shape\":[%s],\"sum\":%.9g}", sf_dtype_name(t->dtype), shape, sum);
        } else {
            printf("  %-40s %-5s (%s)  sum %.9g\n", t->name, sf_dtype_name(t->dtype), shape, sum);
        }
    }
    if (json) printf("],\"metadata\":{");
    for (i = 0; i < st.n_meta; i++) {
        if (json) {
            if (i) printf(",");
            json_string(stdout, st.meta_keys[i]);
            printf(":");
            json_string(stdout, st.meta_values[i]);
        } else {
            if (i == 0) printf("metadata:\n");
            printf("  %s = %s\n", st.meta_keys[i], st.meta_values[i]);
        }
    }
    if (json) printf("}}\n");
    sf_safetensors_free(&st);
    return EXIT_OK;
}


/* ------------------------------------------------------------------------------ meshes */
static int load_mesh_or_fail(sf_context *ctx, const char *path, sf_mesh *m, sf_mesh_load_report *rep)
{
    if (sf_mesh_load(ctx, path, NULL, m, rep) != SF_OK) {
        fprintf(stderr, "shapeflow: %s\n", ctx->message);
        return 0;
    }
    return 1;
}

static const char *format_name(sf_mesh_format f)
{
    return f == SF_MESH_OBJ ? "obj" : f == SF_MESH_OFF ? "off" : f == SF_MESH_PLY ? "ply" : f == SF_MESH_XYZ ? "xyz" : "?";
}

static const char *info_help =
    "usage: shapeflow info MESH [--json]\n"
    "\n"
    "Reads a mesh or point set (OBJ, OFF, PLY, XYZ) and reports its vertices, faces, connected\n"
    "components, bounding box, surface area, mean edge length, boundary and non-manifold edges,\n"
    "and what cleaning (--clean elsewhere) would remove. Nothing is changed.\n";

static int cmd_info(int argc, char **argv)
{
    const char *path = NULL;
    int json = 0, i, nc = 0, boundary = 0, nonmanifold = 0, isolated = 0;
    sf_context ctx = {SF_OK, {0}, NULL, NULL, NULL, 0, NULL, NULL, 0, 0};
    sf_mesh m;
    sf_mesh_load_report rep;
    sf_mesh_clean_report cr;
    sf_mesh_edges e;
    sf_graph g;
    float lo[3], hi[3];
    double area, mel = 0;
    int32_t *comp;
    for (i = 1; i < argc; i++) {
        if (is_help(argv[i])) { fputs(info_help, stdout); return EXIT_OK; }
        else if (strcmp(argv[i], "--json") == 0) json = 1;
        else if (argv[i][0] == '-') return usage_error("info: unknown option '%s'", argv[i]);
        else if (!path) path = argv[i];
        else return usage_error("info: more than one file ('%s')", argv[i]);
    }
    if (!path) return usage_error("info: %s", "no MESH given");
    if (!load_mesh_or_fail(&ctx, path, &m, &rep)) return EXIT_FAILED;
    memset(&e, 0, sizeof e);
    sf_mesh_bounds(&m, lo, hi);
    area = sf_mesh_area(&m);
    sf_mesh_clean(&ctx, &m, 1, NULL, &cr);
    comp = (int32_t *)malloc(sizeof(int32_t) * (size_t)m.n_vertices + 1);
    if (!comp || sf_mesh_edges_build(&ctx, &m, &e) != SF_OK || sf_mesh_graph(&ctx, &m, &g) != SF_OK ||
        sf_graph_components(&ctx, &g, comp, &nc) != SF_OK) {
        fprintf(stderr, "shapeflow: %s: %s\n", path, ctx.message);
        return EXIT_FAILED;
    }
    for (i = 0; i < e.n_edges; i++) { boundary += e.face_count[i] == 1; nonmanifold += e.face_count[i] > 2; mel += 0; }
    for (i = 0; i < g.n_nodes; i++) isolated += g.offsets[i + 1] == g.offsets[i];
    mel = sf_mesh_mean_edge_length(&ctx, &m);
    if (json) {
        printf("{\"file\":"); json_string(stdout, path);
        printf(",\"format\":\"%s\",\"vertices\":%d,\"faces\":%d,\"normals\":%s,\"colors\":%s,\"polygons_triangulated\":%d,"
               "\"components\":%d,\"isolated_vertices\":%d,\"bbox_min\":[%.9g,%.9g,%.9g],\"bbox_max\":[%.9g,%.9g,%.9g],"
               "\"area\":%.9g,\"edges\":%d,\"mean_edge_length\":%.9g,\"boundary_edges\":%d,\"nonmanifold_edges\":%d,"
               "\"clean\":{\"faces_out_of_range\":%d,\"faces_repeated_vertex\":%d,\"faces_zero_area\":%d,\"vertices_unreferenced\":%d}}\n",
               format_name(sf_mesh_format_from_name(path)), m.n_vertices, m.n_faces, m.normals ? "true" : "false",
               m.colors ? "true" : "false", rep.polygons_triangulated, nc, isolated, lo[0], lo[1], lo[2], hi[0], hi[1], hi[2],
               area, e.n_edges, mel, boundary, nonmanifold, cr.faces_out_of_range, cr.faces_repeated_vertex, cr.faces_zero_area,
               cr.vertices_unreferenced);
    } else {
        printf("%s\n", path);
        printf("  vertices            %d%s%s\n", m.n_vertices, m.normals ? " (with normals)" : "", m.colors ? " (with colors)" : "");
        printf("  faces               %d triangles%s", m.n_faces, rep.polygons_triangulated ? "" : "\n");
        if (rep.polygons_triangulated) printf(" (%d polygons split as fans)\n", rep.polygons_triangulated);
        printf("  components          %d (%d isolated vertices)\n", nc, isolated);
        printf("  bounding box        [%g, %g, %g] .. [%g, %g, %g]\n", lo[0], lo[1], lo[2], hi[0], hi[1], hi[2]);
        printf("  surface area        %.9g\n", area);
        printf("  edges               %d, mean length %.6g\n", e.n_edges, mel);
        printf("  boundary edges      %d\n", boundary);
        printf("  non-manifold edges  %d\n", nonmanifold);
        printf("  cleaning would drop %d faces (%d degenerate: %d repeated vertex, %d zero area; %d out of range) and %d unreferenced vertices\n",
               cr.faces_out_of_range + cr.faces_repeated_vertex + cr.faces_zero_area, cr.faces_repeated_vertex + cr.faces_zero_area,
               cr.faces_repeated_vertex, cr.faces_zero_area, cr.faces_out_of_range, cr.vertices_unreferenced);
    }
    free(comp);
    sf_graph_free(&g);
    sf_mesh_edges_free(&e);
    sf_mesh_free(&m);
    sf_context_release(&ctx);
    return EXIT_OK;
}

/* Writes text through the library's atomic writer: a user's file is replaced only when whole. */
typedef struct text_out { const char *(*next)(void *state, char *buf, size_t cap); void *state; } text_out;
static sf_result produce_text(sf_context *ctx, sf_write_fn fn, void *fn_user, void *user)
{
    text_out *t = (text_out *)user;
    char buf[65536];
    const char *chunk;
    while ((chunk = t->next(t->state, buf, sizeof buf)) != NULL)
        if (fn(fn_user, chunk, strlen(chunk))) return sf_error(ctx, SF_ERR_IO, "write failed");
    return SF_OK;
}

typedef struct dist_state { const double *d; int n, at; } dist_state;
static const char *next_distances(void *state, char *buf, size_t cap)
{
    dist_state *s = (dist_state *)state;
    size_t len = 0;
    if (s->at >= s->n) return NULL;
    buf[0] = 0;
    while (s->at < s->n && len + 40 < cap) {
        double v = s->d[s->at++];
        len += (size_t)(isinf(v) ? snprintf(buf + len, cap - len, "inf\n") : snprintf(buf + len, cap - len, "%.9g\n", v));
    }
    return buf;
}

static const char *geodesic_help =
    "usage: shapeflow geodesic MESH --source V [-o FILE]\n"
    "\n"
    "Geodesic distances along the mesh edges (Dijkstra) from vertex V (0-based, as in the file),\n"
    "one per vertex and line, 'inf' where unreachable; to FILE (written atomically) or stdout.\n";

static int cmd_geodesic(int argc, char **argv)
{
    const char *path = NULL, *out = NULL;
    long source = -1;
    int i;
    sf_context ctx = {SF_OK, {0}, NULL, NULL, NULL, 0, NULL, NULL, 0, 0};
    sf_mesh m;
    sf_graph g;
    double *d;
    int32_t src;
    for (i = 1; i < argc; i++) {
        if (is_help(argv[i])) { fputs(geodesic_help, stdout); return EXIT_OK; }
        else if (strcmp(argv[i], "--source") == 0 && i + 1 < argc) {
            char *end;
            source = strtol(argv[++i], &end, 10);
            if (*end || source < 0) return usage_error("geodesic: bad --source '%s'", argv[i]);
        } else if (strcmp(argv[i], "-o") == 0 && i + 1 < argc) out = argv[++i];
        else if (argv[i][0] == '-') return usage_error("geodesic: unknown option '%s'", argv[i]);
        else if (!path) path = argv[i];
        else return usage_error("geodesic: more than one file ('%s')", argv[i]);
    }
    if (!path) return usage_error("geodesic: %s", "no MESH given");
    if (source < 0) return usage_error("geodesic: %s", "--source V is required");
    if (!load_mesh_or_fail(&ctx, path, &m, NULL)) return EXIT_FAILED;
    if (source >= m.n_vertices) {
        fprintf(stderr, "shapeflow: %s: --source %ld is not a vertex (the mesh has %d)\n", path, source, m.n_vertices);
        return EXIT_FAILED;
    }
    src = (int32_t)source;
    d = (double *)malloc(sizeof(double) * (size_t)m.n_vertices);
    if (!d || sf_mesh_graph(&ctx, &m, &g) != SF_OK || sf_dijkstra(&ctx, &g, &src, 1, d, NULL) != SF_OK) {
        fprintf(stderr, "shapeflow: %s: %s\n", path, ctx.message);
        return EXIT_FAILED;
    }
    {
        dist_state st;
        text_out t;
        st.d = d; st.n = m.n_vertices; st.at = 0;
        t.next = next_distances; t.state = &st;
        if (out) {
            if (sf_write_file_atomic(&ctx, out, produce_text, &t) != SF_OK) { fprintf(stderr, "shapeflow: %s\n", ctx.message); return EXIT_FAILED; }
        } else {
            char buf[65536];
            const char *c;
            while ((c = next_distances(&st, buf, sizeof buf)) != NULL) fputs(c, stdout);
        }
    }
    free(d);
    sf_graph_free(&g);
    sf_mesh_free(&m);
    return EXIT_OK;
}

/* A color per patch: golden-ratio hues, so neighbors rarely look alike. */
static void patch_color(int p, unsigned char *rgba)
{
    double h = fmod(p * 0.6180339887498949, 1.0) * 6.0, s = 0.65, v = 0.95, f = h - floor(h);
    double q[6][3] = {{1, f, 0}, {1 - f, 1, 0}, {0, 1, f}, {0, 1 - f, 1}, {f, 0, 1}, {1, 0, 1 - f}};
    int k, i = (int)h % 6;
    for (k = 0; k < 3; k++) rgba[k] = (unsigned char)(255.0 * v * (1 - s + s * q[i][k]) + 0.5);
    rgba[3] = 255;
}

typedef struct json_state { const sf_patch_hierarchy *h; const char *mesh; int level, part, at, row, wrote; } json_state;
/* The patches JSON, produced in pieces: for each level its centers, patch of each vertex and
   patch-graph edges (p < q). */
static const char *next_json(void *state, char *buf, size_t cap)
{
    json_state *s = (json_state *)state;
    size_t len = 0;
    buf[0] = 0;
    while (len + 200 < cap) {
        const sf_patch_level *L;
        if (s->level == 0) {
            len += (size_t)snprintf(buf + len, cap - len, "{\"mesh\":\"%s\",\"vertices\":%d,\"components\":%d,\"clamped\":%s,\"levels\":[",
                                    s->mesh, s->h->n_vertices, s->h->n_components, s->h->clamped ? "true" : "false");
            s->level = 1;
            continue;
        }
        if (s->level >= s->h->n_levels) {
            if (s->level == s->h->n_levels) { len += (size_t)snprintf(buf + len, cap - len, "]}\n"); s->level++; }
            break;
        }
        L = &s->h->levels[s->level];
        if (s->part == 0) {
            len += (size_t)snprintf(buf + len, cap - len, "%s{\"level\":%d,\"patches\":%d,\"requested\":%d,\"centers\":[",
                                    s->level > 1 ? "," : "", s->level, L->n_patches, L->requested);
            s->part = 1; s->at = 0;
        } else if (s->part == 1) {
            if (s->at < L->n_patches) { len += (size_t)snprintf(buf + len, cap - len, s->at ? ",%d" : "%d", L->centers[s->at]); s->at++; }
            else { len += (size_t)snprintf(buf + len, cap - len, "],\"patch_of_vertex\":["); s->part = 2; s->at = 0; }
        } else if (s->part == 2) {
            if (s->at < s->h->n_vertices) { len += (size_t)snprintf(buf + len, cap - len, s->at ? ",%d" : "%d", L->patch_of_vertex[s->at]); s->at++; }
            else { len += (size_t)snprintf(buf + len, cap - len, "],\"edges\":["); s->part = 3; s->at = 0; }
        } else {
            int n_adj = L->graph.offsets[L->n_patches];
            if (s->at < n_adj) {
                while (L->graph.offsets[s->row + 1] <= s->at) s->row++;
                if (s->row < L->graph.adj[s->at]) {        /* each undirected edge once, p < q */
                    len += (size_t)snprintf(buf + len, cap - len, "%s[%d,%d]", s->wrote ? "," : "", s->row, L->graph.adj[s->at]);
                    s->wrote = 1;
                }
                s->at++;
            } else {
                len += (size_t)snprintf(buf + len, cap - len, "]}");
                s->part = 0; s->row = 0; s->wrote = 0;
                s->level++;
            }
        }
    }
    return len ? buf : NULL;
}

static int parse_levels(const char *arg, sf_patch_options *o)
{
    const char *p = arg;
    char *end;
    o->n_levels = 0;
    while (*p) {
        long v = strtol(p, &end, 10);
        if (end == p || v < 1 || v > 100000000 || o->n_levels == SF_MAX_PATCH_LEVELS) return 0;
        o->counts[o->n_levels++] = (int)v;
        if (*end == ',') end++;
        else if (*end) return 0;
        p = end;
    }
    return o->n_levels > 0;
}

static const char *patches_help =
    "usage: shapeflow patches MESH [--levels 800,200,50] [--start V | --seed S] [--clean]\n"
    "                           [-o OUT.ply] [--show-level L] [--json OUT.json]\n"
    "\n"
    "The geodesic patch hierarchy of the matching system: one farthest point sampling run\n"
    "(Dijkstra over the mesh edges), each level's first n centers and their Voronoi cells, the\n"
    "patch graphs. -o writes the mesh as PLY with each vertex colored by its patch at the\n"
    "coarsest level (or --show-level L); --json writes, per level, the centers (vertex indices\n"
    "in FPS order), the patch of every vertex and the patch-graph edges. Vertex indices are the\n"
    "file's unless --clean (drop degenerate faces and unreferenced vertices) renumbers them.\n";

static int cmd_patches(int argc, char **argv)
{
    const char *path = NULL, *out_ply = NULL, *out_json = NULL;
    int i, show = -1, clean = 0;
    sf_context ctx = {SF_OK, {0}, NULL, NULL, NULL, 0, NULL, NULL, 0, 0};
    sf_patch_options o;
    sf_mesh m;
    sf_graph g;
    sf_patch_hierarchy h;
    memset(&o, 0, sizeof o);
    for (i = 1; i < argc; i++) {
        if (is_help(argv[i])) { fputs(patches_help, stdout); return EXIT_OK; }
        else if (strcmp(argv[i], "--levels") == 0 && i + 1 < argc) { if (!parse_levels(argv[++i], &o)) return usage_error("patches: bad --levels '%s'", argv[i]); }
        else if (strcmp(argv[i], "--start") == 0 && i + 1 < argc) {
            char *end;
            long v = strtol(argv[++i], &end, 10);
            if (*end || v < 0 || v > 2000000000L) return usage_error("patches: bad --start '%s'", argv[i]);
            o.use_start_vertex = 1; o.start_vertex = (int)v;
        } else if (strcmp(argv[i], "--seed") == 0 && i + 1 < argc) {
            char *end;
            o.seed = strtoull(argv[++i], &end, 10);
            if (*end) return usage_error("patches: bad --seed '%s'", argv[i]);
        } else if (strcmp(argv[i], "--show-level") == 0 && i + 1 < argc) {
            char *end;
            show = (int)strtol(argv[++i], &end, 10);
            if (*end || show < 0) return usage_error("patches: bad --show-level '%s'", argv[i]);
        } else if (strcmp(argv[i], "-o") == 0 && i + 1 < argc) out_ply = argv[++i];
        else if (strcmp(argv[i], "--json") == 0 && i + 1 < argc) out_json = argv[++i];
        else if (strcmp(argv[i], "--clean") == 0) clean = 1;
        else if (argv[i][0] == '-') return usage_error("patches: unknown option '%s'", argv[i]);
        else if (!path) path = argv[i];
        else return usage_error("patches: more than one file ('%s')", argv[i]);
    }
    if (!path) return usage_error("patches: %s", "no MESH given");
    if (!load_mesh_or_fail(&ctx, path, &m, NULL)) return EXIT_FAILED;
    if (clean) {
        sf_mesh_clean_report cr;
        sf_mesh_clean(&ctx, &m, 0, NULL, &cr);
        printf("cleaned: dropped %d faces and %d vertices\n", cr.faces_out_of_range + cr.faces_repeated_vertex + cr.faces_zero_area,
               cr.vertices_unreferenced);
    }
    o.skip_center_distances = 1;
    if (sf_mesh_graph(&ctx, &m, &g) != SF_OK || sf_patch_hierarchy_build(&ctx, &g, &o, &h) != SF_OK) {
        fprintf(stderr, "shapeflow: %s: %s\n", path, ctx.message);
        return EXIT_FAILED;
    }
    if (show < 0) show = h.n_levels - 1;
    if (show >= h.n_levels) { fprintf(stderr, "shapeflow: --show-level %d: the hierarchy has levels 0..%d\n", show, h.n_levels - 1); return EXIT_USAGE; }
    printf("%s: %d vertices, %d components\n", path, h.n_vertices, h.n_components);
    for (i = 1; i < h.n_levels; i++)
        printf("  level %d: %d patches%s, %d patch-graph edges\n", i, h.levels[i].n_patches,
               h.levels[i].n_patches != h.levels[i].requested ? " (clamped)" : "", h.levels[i].graph.offsets[h.levels[i].n_patches] / 2);
    if (out_ply) {
        sf_mesh_save_options so;
        memset(&so, 0, sizeof so);
        so.format = SF_MESH_PLY;
        free(m.colors);
        m.colors = (unsigned char *)malloc(4 * (size_t)m.n_vertices);
        if (!m.colors) { fprintf(stderr, "shapeflow: out of memory\n"); return EXIT_FAILED; }
        for (i = 0; i < m.n_vertices; i++) patch_color(h.levels[show].patch_of_vertex[i], m.colors + 4 * i);
        if (sf_mesh_save(&ctx, out_ply, &m, &so) != SF_OK) { fprintf(stderr, "shapeflow: %s\n", ctx.message); return EXIT_FAILED; }
        printf("  wrote %s (colored by the patches of level %d)\n", out_ply, show);
    }
    if (out_json) {
        json_state st;
        text_out t;
        const char *base = strrchr(path, '/');
        memset(&st, 0, sizeof st);
        st.h = &h; st.mesh = base ? base + 1 : path;
        t.next = next_json; t.state = &st;
        if (strchr(st.mesh, '"') || strchr(st.mesh, '\\')) st.mesh = "mesh";
        if (sf_write_file_atomic(&ctx, out_json, produce_text, &t) != SF_OK) { fprintf(stderr, "shapeflow: %s\n", ctx.message); return EXIT_FAILED; }
        printf("  wrote %s\n", out_json);
    }
    sf_patch_hierarchy_free(&h);
    sf_graph_free(&g);
    sf_mesh_free(&m);
    return EXIT_OK;
}

/* ------------------------------------------------------------------------------ flow info */
static const char *flow_help =
    "usage: shapeflow flow info --arch NAME [--json]\n"
    "       shapeflow flow info MODEL.safetensors [--json]   (a trained model's metadata)\n"
    "       shapeflow flow train|eval ...              (see 'shapeflow flow train --help')\n"
    "       shapeflow flow data|stats|attributes ...   (the dataset; see 'shapeflow flow data --help')\n"
    "\n"
    "The layers of a deformation-flow network (F1-16, F2-16, F1-32, F2-32, S1-32, S2-32) with\n"
    "their output shapes and parameter counts (weights, biases, BatchNorm gamma and beta; the\n"
    "running statistics are listed apart), and the total.\n"
    "  --json   one JSON object: {\"arch\", \"params\", \"buffers\", \"layers\": [{\"name\", \"kind\",\n"
    "           \"inputs\", \"shape\", \"params\", \"bn\"}]}\n";

static const char *flow_kind_name(sf_flow_layer_kind k)
{
    static const char *const names[] = {"conv", "upconv", "maxpool", "unpool", "linear", "concat", "reshape"};
    return (int)k >= 0 && (int)k < 7 ? names[k] : "?";
}

static int cmd_flow(int argc, char **argv)
{
    const char *arch_name = NULL;
    int json = 0, i, arch;
    sf_context ctx = {SF_OK, {0}, NULL, NULL, NULL, 0, NULL, NULL, 0, 0};
    sf_flownet net;
    size_t total, buffers = 0;
    if (argc < 2 || is_help(argv[1])) { fputs(flow_help, argc < 2 ? stderr : stdout); return argc < 2 ? EXIT_USAGE : EXIT_OK; }
    if (strcmp(argv[1], "data") == 0) return cmd_flow_data(argc, argv);
    if (strcmp(argv[1], "stats") == 0) return cmd_flow_stats(argc, argv);
    if (strcmp(argv[1], "attributes") == 0) return cmd_flow_attributes(argc, argv);
    if (strcmp(argv[1], "train") == 0) return cmd_flow_train(argc, argv);
    if (strcmp(argv[1], "eval") == 0) return cmd_flow_eval(argc, argv);
    if (strcmp(argv[1], "shape") == 0) return cmd_flow_shape(argc, argv);
    if (strcmp(argv[1], "info") != 0) return usage_error("flow: unknown action '%s' (have info, train, eval, data, stats, attributes)", argv[1]);
    for (i = 2; i < argc; i++)   /* flow info MODEL: a trained model's metadata */
        if (argv[i][0] != '-' && (i == 2 || strcmp(argv[i - 1], "--arch") != 0)) return cmd_flow_info(argc, argv);
    for (i = 2; i < argc; i++) {
        if (is_help(argv[i])) { fputs(flow_help, stdout); return EXIT_OK; }
        else if (strcmp(argv[i], "--json") == 0) json = 1;
        else if (strcmp(argv[i], "--arch") == 0 && i + 1 < argc) arch_name = argv[++i];
        else return usage_error("flow info: unknown option '%s'", argv[i]);
    }
    if (!arch_name) return usage_error("flow info: --arch NAME is required%s", "");
    arch = sf_flow_arch_from_name(arch_name);
    if (arch < 0) return usage_error("flow info: unknown architecture '%s' (have F1-16, F2-16, F1-32, F2-32, S1-32, S2-32)", arch_name);
    if (sf_flownet_layout(&ctx, &net, (sf_flow_arch)arch) != SF_OK) { fprintf(stderr, "shapeflow: %s\n", ctx.message); return EXIT_FAILED; }
    total = sf_flownet_num_params(&net);
    for (i = 0; i < net.n_layers; i++) if (net.layers[i].bn_act) buffers += 2 * (size_t)net.layers[i].channels;
    if (json) {
        printf("{\"arch\":\"%s\",\"resolution\":%d,\"intentions\":%d,\"params\":%lu,\"buffers\":%lu,\"layers\":[",
               sf_flow_arch_name(net.arch), net.res, net.n_intentions, (unsigned long)total, (unsigned long)buffers);
        for (i = 0; i < net.n_layers; i++) {
            const sf_flow_layer *l = &net.layers[i];
            int k;
            printf("%s{\"name\":\"%s\",\"kind\":\"%s\",\"inputs\":[", i ? "," : "", l->name, flow_kind_name(l->kind));
            for (k = 0; k < l->n_in; k++) {
                int s = l->in[k];
                const char *nm = s == 0 ? "voxels" : s == 1 ? "intentions" : net.layers[s - 2].name;
                printf("%s\"%s\"", k ? "," : "", nm);
            }
            if (l->res) printf("],\"shape\":[%d,%d,%d,%d]", l->channels, l->res, l->res, l->res);
            else printf("],\"shape\":[%d]", l->channels);
            printf(",\"params\":%lu,\"bn\":%s%s%s%s}", (unsigned long)sf_flow_layer_num_params(l), l->bn_act ? "true" : "false",
                   l->role ? ",\"role\":\"" : "", l->role == SF_FLOW_ROLE_OUTPUT ? "output" : l->role == SF_FLOW_ROLE_P8 ? "p8" : l->role == SF_FLOW_ROLE_P16 ? "p16" : "",
                   l->role ? "\"" : "");
        }
        printf("]}\n");
    } else {
        printf("%s: input (1, %d, %d, %d) voxels + (%d) intentions\n", sf_flow_arch_name(net.arch), net.res, net.res, net.res, net.n_intentions);
        printf("%-10s %-8s %-28s %-18s %12s\n", "layer", "kind", "input", "output", "params");
        for (i = 0; i < net.n_layers; i++) {
            const sf_flow_layer *l = &net.layers[i];
            char in[64], shape[32];
            int k, at = 0;
            in[0] = 0;
            for (k = 0; k < l->n_in; k++) {
                int s = l->in[k];
                at += snprintf(in + at, sizeof in - (size_t)at, "%s%s", k ? "+" : "", s == 0 ? "voxels" : s == 1 ? "intentions" : net.layers[s - 2].name);
                if (at >= (int)sizeof in) break;
            }
            if (l->res) snprintf(shape, sizeof shape, "(%d, %d, %d, %d)", l->channels, l->res, l->res, l->res);
            else snprintf(shape, sizeof shape, "(%d)", l->channels);
            printf("%-10s %-8s %-28s %-18s %12lu%s%s\n", l->name, flow_kind_name(l->kind), in, shape, (unsigned long)sf_flow_layer_num_params(l),
                   l->bn_act ? "  +bn,lrelu" : "", l->role == SF_FLOW_ROLE_OUTPUT ? "  output" : l->role == SF_FLOW_ROLE_P8 ? "  p8" : l->role == SF_FLOW_ROLE_P16 ? "  p16" : "");
        }
        printf("parameters: %lu (running statistics: %lu more values)\n", (unsigned long)total, (unsigned long)buffers);
    }
    return EXIT_OK;
}

/* ------------------------------------------------------------------------------ voxelize, scan, ffd */

/* "x,y,z" -> 3 finite floats; 0 on error. */
static int parse_vec3(const char *s, float v[3])
{
    int k;
    for (k = 0; k < 3; k++) {
        char *end;
        double d = strtod(s, &end);
        if (end == s || !(fabs(d) <= FLT_MAX)) return 0;
        v[k] = (float)d;
        s = end;
        if (k < 2) { if (*s != ',') return 0; s++; }
    }
    return *s == 0;
}

static int parse_float(const char *s, float *v)
{
    char *end;
    double d = strtod(s, &end);
    if (end == s || *end || !(fabs(d) <= FLT_MAX)) return 0;
    *v = (float)d;
    return 1;
}

static const char *voxelize_help =
    "usage: shapeflow voxelize SHAPE --res R [--fill] [--margin M] -o OUT.binvox [--json]\n"
    "\n"
    "Voxelizes a mesh (every voxel a triangle touches) or a point set (every voxel holding a point)\n"
    "into an R^3 grid over the shape cube: centered on the bounding box, side = largest extent x\n"
    "(1 + 2 M), M = 0.05 by default (--margin 0 for none). --fill also sets the voxels enclosed by\n"
    "the surface. The grid is written as binvox (atomically), its cube as translate/scale.\n"
    "  --json   {\"file\", \"res\", \"occupied\", \"lo\", \"hi\"}\n";

static int cmd_voxelize(int argc, char **argv)
{
    const char *path = NULL, *out = NULL;
    int i, json = 0;
    sf_context ctx = {SF_OK, {0}, NULL, NULL, NULL, 0, NULL, NULL, 0, 0};
    sf_voxelize_options o;
    sf_mesh m;
    sf_voxel_grid g;
    memset(&o, 0, sizeof o);
    for (i = 1; i < argc; i++) {
        if (is_help(argv[i])) { fputs(voxelize_help, stdout); return EXIT_OK; }
        else if (strcmp(argv[i], "--json") == 0) json = 1;
        else if (strcmp(argv[i], "--fill") == 0) o.fill = 1;
        else if (strcmp(argv[i], "--res") == 0 && i + 1 < argc) {
            if ((o.res = parse_count(argv[++i])) < 0 || o.res > SF_VOXEL_MAX_RES) return usage_error("voxelize: bad --res '%s' (1 to 512)", argv[i]);
        } else if (strcmp(argv[i], "--margin") == 0 && i + 1 < argc) {
            if (!parse_float(argv[++i], &o.margin) || o.margin < 0 || o.margin > 10) return usage_error("voxelize: bad --margin '%s' (0 to 10)", argv[i]);
            if (o.margin == 0) o.margin = -1;   /* the library's "none" */
        } else if (strcmp(argv[i], "-o") == 0 && i + 1 < argc) out = argv[++i];
        else if (argv[i][0] == '-') return usage_error("voxelize: unknown option '%s'", argv[i]);
        else if (!path) path = argv[i];
        else return usage_error("voxelize: more than one shape ('%s')", argv[i]);
    }
    if (!path) return usage_error("voxelize: %s", "no SHAPE given");
    if (o.res <= 0) return usage_error("voxelize: %s", "--res R is required");
    if (!out) return usage_error("voxelize: %s", "-o OUT.binvox is required");
    if (!load_mesh_or_fail(&ctx, path, &m, NULL)) return EXIT_FAILED;
    if (sf_voxelize_mesh(&ctx, &m, &o, &g) != SF_OK) { fprintf(stderr, "shapeflow: %s: %s\n", path, ctx.message); return EXIT_FAILED; }
    if (sf_binvox_save(&ctx, out, &g) != SF_OK) return fail_ctx(&ctx);
    if (json) {
        printf("{\"file\":"); json_string(stdout, out);
        printf(",\"res\":%d,\"occupied\":%lu,\"lo\":[%.9g,%.9g,%.9g],\"hi\":[%.9g,%.9g,%.9g]}\n", g.res, (unsigned long)sf_voxel_count(&g),
               g.cube.lo[0], g.cube.lo[1], g.cube.lo[2], g.cube.hi[0], g.cube.hi[1], g.cube.hi[2]);
    } else {
        printf("%s: %d^3 %s voxels of %s, %lu occupied, cube [%g, %g, %g] .. [%g, %g, %g]\n", out, g.res, o.fill ? "solid" : "surface",
               m.n_faces ? "a mesh" : "a point set", (unsigned long)sf_voxel_count(&g), g.cube.lo[0], g.cube.lo[1], g.cube.lo[2],
               g.cube.hi[0], g.cube.hi[1], g.cube.hi[2]);
    }
    sf_voxel_grid_free(&g);
    sf_mesh_free(&m);
    sf_context_release(&ctx);
    return EXIT_OK;
}

static const char *scan_help =
    "usage: shapeflow scan MESH [--camera X,Y,Z] [--target X,Y,Z] [--up X,Y,Z] [--size WxH] [--fov DEG]\n"
    "                      [--stride S] [--seed N] -o OUT.ply [--json]\n"
    "\n"
    "Simulates a single-view depth scan: a pinhole camera (default 640x480, 45 degrees vertical field\n"
    "of view, like a Kinect) casts one ray through every S-th pixel and keeps the nearest hits. The\n"
    "camera is given in the mesh's coordinates; by default it looks at the center of the shape cube\n"
    "from a random direction (seeded by --seed, default 1) far enough to see the whole shape.\n"
    "Writes the points with normals facing the camera as a PLY point set (atomically).\n"
    "  --json   {\"file\", \"points\", \"rays\", \"camera\", \"target\", \"up\"}\n";

static int cmd_scan(int argc, char **argv)
{
    const char *path = NULL, *out = NULL;
    int i, json = 0, have_cam = 0, have_target = 0;
    long seed = 1;
    sf_context ctx = {SF_OK, {0}, NULL, NULL, NULL, 0, NULL, NULL, 0, 0};
    sf_scan_options o;
    sf_camera cam;
    sf_mesh m, pts;
    sf_bvh bvh;
    sf_scan s;
    sf_cube cube;
    sf_rng rng;
    memset(&o, 0, sizeof o);
    memset(&cam, 0, sizeof cam);
    for (i = 1; i < argc; i++) {
        if (is_help(argv[i])) { fputs(scan_help, stdout); return EXIT_OK; }
        else if (strcmp(argv[i], "--json") == 0) json = 1;
        else if (strcmp(argv[i], "--camera") == 0 && i + 1 < argc) {
            if (!parse_vec3(argv[++i], cam.position)) return usage_error("scan: bad --camera '%s' (X,Y,Z)", argv[i]);
            have_cam = 1;
        } else if (strcmp(argv[i], "--target") == 0 && i + 1 < argc) {
            if (!parse_vec3(argv[++i], cam.target)) return usage_error("scan: bad --target '%s' (X,Y,Z)", argv[i]);
            have_target = 1;
        } else if (strcmp(argv[i], "--up") == 0 && i + 1 < argc) {
            if (!parse_vec3(argv[++i], cam.up)) return usage_error("scan: bad --up '%s' (X,Y,Z)", argv[i]);
        } else if (strcmp(argv[i], "--size") == 0 && i + 1 < argc) {
            char *end;
            long w = strtol(argv[++i], &end, 10), h;
            if (*end != 'x' || w < 1 || w > 16384) return usage_error("scan: bad --size '%s' (WxH)", argv[i]);
            h = strtol(end + 1, &end, 10);
            if (*end || h < 1 || h > 16384) return usage_error("scan: bad --size '%s' (WxH)", argv[i]);
            cam.width = (int)w; cam.height = (int)h;
        } else if (strcmp(argv[i], "--fov") == 0 && i + 1 < argc) {
            if (!parse_float(argv[++i], &cam.fov_y_degrees) || !(cam.fov_y_degrees > 0 && cam.fov_y_degrees < 180))
                return usage_error("scan: bad --fov '%s' (degrees, 0 to 180)", argv[i]);
        } else if (strcmp(argv[i], "--stride") == 0 && i + 1 < argc) {
            if ((o.stride = parse_count(argv[++i])) < 0) return usage_error("scan: bad --stride '%s'", argv[i]);
        } else if (strcmp(argv[i], "--seed") == 0 && i + 1 < argc) {
            char *end;
            seed = strtol(argv[++i], &end, 10);
            if (*end || seed < 0) return usage_error("scan: bad --seed '%s'", argv[i]);
        } else if (strcmp(argv[i], "-o") == 0 && i + 1 < argc) out = argv[++i];
        else if (argv[i][0] == '-') return usage_error("scan: unknown option '%s'", argv[i]);
        else if (!path) path = argv[i];
        else return usage_error("scan: more than one mesh ('%s')", argv[i]);
    }
    if (!path) return usage_error("scan: %s", "no MESH given");
    if (!out) return usage_error("scan: %s", "-o OUT.ply is required");
    if (!load_mesh_or_fail(&ctx, path, &m, NULL)) return EXIT_FAILED;
    if (m.n_faces == 0) { fprintf(stderr, "shapeflow: %s: a point set has no surface to scan\n", path); return EXIT_FAILED; }
    if (sf_shape_cube(&ctx, m.positions, m.n_vertices, 0, &cube) != SF_OK || sf_bvh_build(&ctx, &m, &bvh) != SF_OK) {
        fprintf(stderr, "shapeflow: %s: %s\n", path, ctx.message);
        return EXIT_FAILED;
    }
    o.camera = cam;
    if (!have_cam) {
        sf_rng_seed(&rng, (uint64_t)seed, 0);
        sf_camera_around(&cube, &rng, cam.fov_y_degrees, &o.camera);
        o.camera.width = cam.width; o.camera.height = cam.height;
        memcpy(o.camera.up, cam.up, sizeof cam.up);
    }
    if (have_target) memcpy(o.camera.target, cam.target, sizeof cam.target);
    else if (have_cam) for (i = 0; i < 3; i++) o.camera.target[i] = 0.5f * (cube.lo[i] + cube.hi[i]);
    if (sf_depth_scan(&ctx, &bvh, &m, &o, &s) != SF_OK) return fail_ctx(&ctx);
    if (sf_mesh_alloc(&ctx, &pts, s.n_points, 0, 1, 0) != SF_OK) return fail_ctx(&ctx);
    memcpy(pts.positions, s.points, sizeof(float) * 3 * (size_t)s.n_points);
    memcpy(pts.normals, s.normals, sizeof(float) * 3 * (size_t)s.n_points);
    if (s.n_points == 0) fprintf(stderr, "shapeflow: %s: warning: the camera sees nothing of the mesh\n", path);
    if (sf_mesh_save(&ctx, out, &pts, NULL) != SF_OK) return fail_ctx(&ctx);
    {
        int w = o.camera.width ? o.camera.width : 640, h = o.camera.height ? o.camera.height : 480, st = o.stride ? o.stride : 1;
        long rays = (long)((w + st - 1) / st) * ((h + st - 1) / st);
        const float *p = o.camera.position, *t = o.camera.target;
        if (json) {
            printf("{\"file\":"); json_string(stdout, out);
            printf(",\"points\":%d,\"rays\":%ld,\"camera\":[%.9g,%.9g,%.9g],\"target\":[%.9g,%.9g,%.9g]}\n", s.n_points, rays, p[0], p[1], p[2], t[0], t[1], t[2]);
        } else {
            printf("%s: %d points from %ld rays, camera (%g, %g, %g) looking at (%g, %g, %g)\n", out, s.n_points, rays, p[0], p[1], p[2], t[0], t[1], t[2]);
        }
    }
    sf_mesh_free(&pts);
    sf_scan_free(&s);
    sf_bvh_free(&bvh);
    sf_mesh_free(&m);
    sf_context_release(&ctx);
    return EXIT_OK;
}

static const char *ffd_help =
    "usage: shapeflow ffd apply SHAPE --flow FLOW.safetensors -o OUT [--threads T]\n"
    "       shapeflow ffd fit SRC DST --res R [--basis bspline|bernstein] [--margin M] [--damping D]\n"
    "                         [--smoothness S] -o FLOW.safetensors [--threads T] [--json]\n"
    "\n"
    "apply: deforms a mesh or point set by a flow (free-form deformation whose lattice vertices are\n"
    "       the voxel centers of the flow's cube). The flow file holds the float tensor \"flow\"\n"
    "       (R, R, R, 3), axes x, y, z (z fastest), and the metadata \"lo\", \"hi\" (\"x,y,z\") and\n"
    "       \"basis\" (bspline when absent). The output format follows OUT's extension.\n"
    "fit:   the least-squares flow that moves SRC's vertices to DST's (the same count and order),\n"
    "       on the R^3 lattice of SRC's shape cube (margin M, default 0.05), by conjugate gradients\n"
    "       with damping D x the mean diagonal (default 1e-4) and, with --smoothness S, S x the mean\n"
    "       diagonal x the squared differences of neighboring touched vertices (default none: the\n"
    "       paper's Eq. 2; try 0.03 when few points cover a fine lattice); lattice vertices no point\n"
    "       touches get zero. Prints the residual.\n"
    "       --json  {\"file\", \"res\", \"basis\", \"points\", \"iterations\", \"converged\", \"active\",\n"
    "               \"rms_residual\", \"max_residual\", \"rms_displacement\"}\n"
    "Outputs are written atomically.\n";

static int cmd_ffd(int argc, char **argv)
{
    const char *paths[2] = {NULL, NULL}, *out = NULL, *flow_path = NULL;
    int i, n_paths = 0, json = 0, res = 0, basis = SF_FFD_BSPLINE, fit, threads = 1;
    float margin = 0;
    double damping = 0, smoothness = 0;
    sf_context ctx = {SF_OK, {0}, NULL, NULL, NULL, 0, NULL, NULL, 0, 0};
    sf_thread_pool *pool = NULL;
    if (argc < 2 || is_help(argv[1])) { fputs(ffd_help, argc < 2 ? stderr : stdout); return argc < 2 ? EXIT_USAGE : EXIT_OK; }
    if (strcmp(argv[1], "apply") != 0 && strcmp(argv[1], "fit") != 0) return usage_error("ffd: unknown action '%s' (apply, fit)", argv[1]);
    fit = strcmp(argv[1], "fit") == 0;
    for (i = 2; i < argc; i++) {
        if (is_help(argv[i])) { fputs(ffd_help, stdout); return EXIT_OK; }
        else if (strcmp(argv[i], "--json") == 0 && fit) json = 1;
        else if (strcmp(argv[i], "--flow") == 0 && i + 1 < argc && !fit) flow_path = argv[++i];
        else if (strcmp(argv[i], "--threads") == 0 && i + 1 < argc) {
            if ((threads = parse_count(argv[++i])) < 0 || threads > 256) return usage_error("ffd: bad --threads '%s'", argv[i]);
        }
        else if (strcmp(argv[i], "--res") == 0 && i + 1 < argc && fit) {
            if ((res = parse_count(argv[++i])) < 0 || res > SF_VOXEL_MAX_RES) return usage_error("ffd fit: bad --res '%s' (1 to 512)", argv[i]);
        } else if (strcmp(argv[i], "--basis") == 0 && i + 1 < argc && fit) {
            if ((basis = sf_ffd_basis_from_name(argv[++i])) < 0) return usage_error("ffd fit: unknown --basis '%s' (bspline, bernstein)", argv[i]);
        } else if (strcmp(argv[i], "--margin") == 0 && i + 1 < argc && fit) {
            if (!parse_float(argv[++i], &margin) || margin < 0 || margin > 10) return usage_error("ffd fit: bad --margin '%s' (0 to 10)", argv[i]);
            if (margin == 0) margin = -1;
        } else if (strcmp(argv[i], "--smoothness") == 0 && i + 1 < argc && fit) {
            float d;
            if (!parse_float(argv[++i], &d) || d < 0 || d > 100) return usage_error("ffd fit: bad --smoothness '%s' (0 to 100)", argv[i]);
            smoothness = d;
        } else if (strcmp(argv[i], "--damping") == 0 && i + 1 < argc && fit) {
            float d;
            if (!parse_float(argv[++i], &d) || d < 0 || d > 1) return usage_error("ffd fit: bad --damping '%s' (0 to 1)", argv[i]);
            damping = d > 0 ? d : -1;
        } else if (strcmp(argv[i], "-o") == 0 && i + 1 < argc) out = argv[++i];
        else if (argv[i][0] == '-') return usage_error("ffd: unknown option '%s'", argv[i]);
        else if (n_paths < (fit ? 2 : 1)) paths[n_paths++] = argv[i];
        else return usage_error("ffd: too many files ('%s')", argv[i]);
    }
    if (n_paths < (fit ? 2 : 1)) return usage_error("ffd: %s", fit ? "SRC and DST are required" : "no SHAPE given");
    if (!out) return usage_error("ffd: %s", "-o OUT is required");
    if (threads > 1) { pool = sf_thread_pool_create(threads); sf_context_set_thread_pool(&ctx, pool); }
    if (!fit) {
        sf_flow_field f;
        sf_mesh m;
        if (!flow_path) return usage_error("ffd apply: %s", "--flow FLOW.safetensors is required");
        if (sf_flow_field_load(&ctx, flow_path, &f) != SF_OK) return fail_ctx(&ctx);
        if (!load_mesh_or_fail(&ctx, paths[0], &m, NULL)) return EXIT_FAILED;
        if (sf_ffd_apply_mesh(&ctx, &f, &m) != SF_OK || sf_mesh_save(&ctx, out, &m, NULL) != SF_OK) return fail_ctx(&ctx);
        printf("%s: %d vertices deformed by the %d^3 %s flow of %s\n", out, m.n_vertices, f.res, sf_ffd_basis_name(f.basis), flow_path);
        sf_mesh_free(&m);
        sf_flow_field_free(&f);
    } else {
        sf_mesh a, b;
        sf_cube cube;
        sf_flow_field f;
        sf_ffd_fit_options fo;
        sf_ffd_fit_report rep;
        if (res <= 0) return usage_error("ffd fit: %s", "--res R is required");
        if (!load_mesh_or_fail(&ctx, paths[0], &a, NULL) || !load_mesh_or_fail(&ctx, paths[1], &b, NULL)) return EXIT_FAILED;
        if (a.n_vertices != b.n_vertices) {
            fprintf(stderr, "shapeflow: ffd fit: %s has %d vertices, %s has %d (they must correspond one to one)\n", paths[0], a.n_vertices, paths[1], b.n_vertices);
            return EXIT_FAILED;
        }
        memset(&fo, 0, sizeof fo);
        fo.damping = damping;
        fo.smoothness = smoothness;
        if (sf_shape_cube(&ctx, a.positions, a.n_vertices, margin, &cube) != SF_OK ||
            sf_flow_field_alloc(&ctx, &f, res, &cube, (sf_ffd_basis)basis) != SF_OK ||
            sf_ffd_fit(&ctx, &f, a.positions, b.positions, a.n_vertices, &fo, &rep) != SF_OK ||
            sf_flow_field_save(&ctx, out, &f) != SF_OK)
            return fail_ctx(&ctx);
        if (json) {
            printf("{\"file\":"); json_string(stdout, out);
            printf(",\"res\":%d,\"basis\":\"%s\",\"points\":%d,\"iterations\":%d,\"converged\":%s,\"active\":%d,\"rms_residual\":%.6g,"
                   "\"max_residual\":%.6g,\"rms_displacement\":%.6g}\n", res, sf_ffd_basis_name(f.basis), a.n_vertices, rep.iterations,
                   rep.converged ? "true" : "false", rep.n_active, rep.rms_residual, rep.max_residual, rep.rms_target);
        } else {
            printf("%s: %d^3 %s flow from %d point pairs: %d CG iterations%s, %d lattice vertices touched; residual rms %.4g, max %.4g "
                   "(displacements: rms %.4g)\n", out, res, sf_ffd_basis_name(f.basis), a.n_vertices, rep.iterations,
                   rep.converged ? "" : " (not converged)", rep.n_active, rep.rms_residual, rep.max_residual, rep.rms_target);
        }
        sf_flow_field_free(&f);
        sf_mesh_free(&a);
        sf_mesh_free(&b);
    }
    sf_thread_pool_destroy(pool);
    sf_context_release(&ctx);
    return EXIT_OK;
}

/* ------------------------------------------------------------------------------ bench */
double now_seconds(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;
}

static int cmp_double(const void *a, const void *b)
{
    double x = *(const double *)a, y = *(const double *)b;
    return x < y ? -1 : x > y;
}

static const char *bench_help =
    "usage: shapeflow bench matmul [--threads T] [--sizes 256,512,1024,2048] [--repeat N] [--json]\n"
    "       shapeflow bench patches --mesh FILE [--threads T] [--repeat N] [--json]\n"
    "       shapeflow bench feastconv --mesh FILE [--threads T] [--repeat N] [--json]\n"
    "       shapeflow bench conv3d [--threads T] [--batch B] [--layers | --nets | --net CASE] [--repeat N] [--json]\n"
    "       shapeflow bench voxel|ffd|scan [--mesh FILE] [--threads T] [--repeat N] [--dump DIR] [--json]\n"
    "       shapeflow bench trainer [--threads T] [--batch B] [--repeat N] [--json]\n"
    "       shapeflow bench render [--mesh FILE] [--repeat N] [--dump DIR] [--json]\n"
    "\n"
    "matmul:  C = A B for square float32 matrices with sf_sgemm.\n"
    "         --json: {\"bench\":\"matmul\",\"case\":\"1024\",\"threads\":1,\"median_ms\":..,\"gflops\":..}\n"
    "patches: case hierarchy (FPS to 800 centers, Voronoi cells of 800/200/50, patch graphs, overlap\n"
    "         pairs) and case center-distances (the geodesic matrices between the centers of every level).\n"
    "         --json: {\"bench\":\"patches\",\"case\":..,\"mesh\":..,\"vertices\":..,\"threads\":..,\"median_ms\":..}\n"
    "feastconv: FeaStConv with 9 heads on the mesh's vertex graph, cases 6-32, 32-64, 64-64, 128-128\n"
    "         (in-out channels), passes fwd and fwd+bwd; peak_mb is the tape arena plus scratch.\n"
    "         --json: {\"bench\":\"feastconv\",\"case\":\"64-64\",\"pass\":\"fwd+bwd\",\"threads\":1,\"median_ms\":..}\n"
    "conv3d:  every distinct convolution of F2-32 and F1-16 (case Cin-Cout@R, R the output grid, kind\n"
    "         conv or upconv, passes fwd and fwd+bwd, batch B, default 1), then whole networks: a\n"
    "         training step (forward, loss, backward, Adam) of F1-16, F2-16, F2-32 at batch 1 and 8,\n"
    "         and F1-16 and F2-32 inference at batch 1 (at most 5 runs at batch 8; --net F2-32/infer\n"
    "         runs one of these cases). GFLOP/s counts the useful\n"
    "         multiply-adds (an upconvolution's 1/8). peak_mb: tape, scratch, and for networks the\n"
    "         parameters, gradients, Adam state and BatchNorm statistics.\n"
    "         --json: {\"bench\":\"conv3d\",\"case\":..,\"batch\":..,\"threads\":..,\"median_ms\":..,\"gflops\":..}\n"
    "voxel:   voxelization of a mesh of >= 100k triangles (FILE midpoint-subdivided until it is that\n"
    "         large, or a bumpy sphere of 100,352 triangles) at 32^3 and 64^3, surface and solid.\n"
    "ffd:     FFD of 1M points sampled on the surface by a smooth 32^3 flow, and fitting that flow\n"
    "         back from 20k of them, both bases. scan: the BVH build and a 640x480 depth scan.\n"
    "         --dump DIR writes the inputs and results for tools/check_geometry_numpy.py.\n"
    "         --json: {\"bench\":\"voxel\",\"case\":\"solid@64\",\"threads\":1,\"median_ms\":..} (ffd adds\n"
    "         mpoints_per_s, scan mrays_per_s)\n"
    "trainer: the training loop's own cost: an F1-16 step (default batch 8) run bare, as bench conv3d\n"
    "         does it, against the same step run by sf_trainer (progress, a JSON-lines log, checks),\n"
    "         one of each a round; then the loop's own work per step on a one-value model (least of\n"
    "         5 runs of 20000 steps). --json: {\"bench\":\"trainer\",\"bare_ms\":..,\"trainer_ms\":..,\"overhead_pct\":..},\n"
    "         {\"bench\":\"trainer\",\"case\":\"loop-alone\",\"overhead_us\":..,\"pct_of_f1_16_step\":..}\n"
    "render:  1024x768 pictures of the >= 100k-triangle mesh (as bench voxel): smooth shading without\n"
    "         and with 2x2 supersampling, flat, the vertices as splats; then the PNG of the picture.\n"
    "         first_ms includes the first touch of the buffers; median_ms reuses them (one context).\n"
    "Each figure is the median of N runs (default 7, at least 5) after a warm-up run. --threads\n"
    "uses the built-in pool (default 1). Freed memory is kept by malloc between runs (glibc\n"
    "mallopt), as a program that reuses its buffers would have it.\n";

static double median_of(double *t, int n)
{
    qsort(t, (size_t)n, sizeof *t, cmp_double);
    return n % 2 ? t[n / 2] : 0.5 * (t[n / 2 - 1] + t[n / 2]);
}

/* What the mesh benchmarks share: options, the mesh and its graph, the thread pool. */
typedef struct mesh_bench {
    const char *path, *base;
    int threads, repeat, json;
    sf_context ctx;
    sf_thread_pool *pool;
    sf_mesh m;
    sf_graph g;
} mesh_bench;

/* The options every mesh and geometry benchmark takes. Returns -1 when parsed, else the exit
   code; --dump only where dump is non-NULL. */
static int bench_parse(int argc, char **argv, const char *who, const char **mesh, const char **dump,
                       int *threads, int *repeat, int *json)
{
    int i;
    *threads = 1;
    *repeat = 7;
    for (i = 2; i < argc; i++) {
        if (is_help(argv[i])) { fputs(bench_help, stdout); return EXIT_OK; }
        else if (strcmp(argv[i], "--json") == 0) *json = 1;
        else if (strcmp(argv[i], "--mesh") == 0 && i + 1 < argc) *mesh = argv[++i];
        else if (dump && strcmp(argv[i], "--dump") == 0 && i + 1 < argc) *dump = argv[++i];
        else if (strcmp(argv[i], "--threads") == 0 && i + 1 < argc) {
            if ((*threads = parse_count(argv[++i])) < 0 || *threads > 256) return usage_error("bench: bad --threads '%s'", argv[i]);
        } else if (strcmp(argv[i], "--repeat") == 0 && i + 1 < argc) {
            if ((*repeat = parse_count(argv[++i])) < 0 || *repeat > 63) return usage_error("bench: bad --repeat '%s'", argv[i]);
            if (*repeat < 5) *repeat = 5;
        } else {
            fprintf(stderr, "shapeflow: bench %s: unknown option '%s' (see --help)\n", who, argv[i]);
            return EXIT_USAGE;
        }
    }
    return -1;
}

/* Returns -1 when set up, else the exit code. */
static int mesh_bench_setup(mesh_bench *b, int argc, char **argv, const char *who)
{
    int rc;
    memset(b, 0, sizeof *b);
    if ((rc = bench_parse(argc, argv, who, &b->path, NULL, &b->threads, &b->repeat, &b->json)) >= 0) return rc;
    if (!b->path) { fprintf(stderr, "shapeflow: bench %s: --mesh FILE is required (see --help)\n", who); return EXIT_USAGE; }
    if (!load_mesh_or_fail(&b->ctx, b->path, &b->m, NULL)) return EXIT_FAILED;
    if (sf_mesh_graph(&b->ctx, &b->m, &b->g) != SF_OK) { fprintf(stderr, "shapeflow: %s: %s\n", b->path, b->ctx.message); return EXIT_FAILED; }
    if (b->threads > 1) { b->pool = sf_thread_pool_create(b->threads); sf_context_set_thread_pool(&b->ctx, b->pool); }
    b->base = strrchr(b->path, '/');
    b->base = b->base ? b->base + 1 : b->path;
    return -1;
}

static void mesh_bench_release(mesh_bench *b)
{
    sf_graph_free(&b->g);
    sf_mesh_free(&b->m);
    sf_thread_pool_destroy(b->pool);
    sf_context_release(&b->ctx);
}

static int bench_patches(int argc, char **argv)
{
    mesh_bench B;
    int r, c, rc = mesh_bench_setup(&B, argc, argv, "patches"), repeat = B.repeat;
    sf_context *ctxp = &B.ctx;
    sf_patch_hierarchy h;
    sf_patch_options o;
    double times[64];
    if (rc >= 0) return rc;
    memset(&o, 0, sizeof o);
    o.use_start_vertex = 1;
    o.skip_center_distances = 1;
    if (!B.json) printf("%-18s %-24s %9s %8s %12s\n", "case", "mesh", "vertices", "threads", "median ms");
    for (c = 0; c < 2; c++) {
        const char *name = c == 0 ? "hierarchy" : "center-distances";
        for (r = 0; r <= repeat; r++) {
            double t0 = now_seconds(), t;
            sf_result res;
            if (c == 0) {
                res = sf_patch_hierarchy_build(ctxp, &B.g, &o, &h);
                t = now_seconds() - t0;
                if (res == SF_OK) sf_patch_hierarchy_free(&h);
            } else {
                if (r == 0 && sf_patch_hierarchy_build(ctxp, &B.g, &o, &h) != SF_OK) break;
                t0 = now_seconds();
                res = sf_patch_hierarchy_center_distances(ctxp, &B.g, &h);
                t = now_seconds() - t0;
                if (r == repeat) sf_patch_hierarchy_free(&h);
            }
            if (res != SF_OK) { fprintf(stderr, "shapeflow: %s: %s\n", B.path, B.ctx.message); return EXIT_FAILED; }
            if (r > 0) times[r - 1] = t;   /* run 0 is the warm-up */
        }
        if (B.json) printf("{\"bench\":\"patches\",\"case\":\"%s\",\"mesh\":\"%s\",\"vertices\":%d,\"threads\":%d,\"median_ms\":%.4f}\n",
                         name, B.base, B.m.n_vertices, B.threads, median_of(times, repeat) * 1e3);
        else printf("%-18s %-24s %9d %8d %12.3f\n", name, B.base, B.m.n_vertices, B.threads, median_of(times, repeat) * 1e3);
        fflush(stdout);
    }
    mesh_bench_release(&B);
    return EXIT_OK;
}


static int bench_feastconv(int argc, char **argv)
{
    mesh_bench B;
    int i, r, cs, pass, rc = mesh_bench_setup(&B, argc, argv, "feastconv"), repeat = B.repeat, json = B.json;
    int cases[4][2] = {{6, 32}, {32, 64}, {64, 64}, {128, 128}}, heads = 9;
    sf_context *ctxp = &B.ctx;
    double times[64];
    if (rc >= 0) return rc;
    if (!json) printf("%-8s %-8s %8s %12s %10s\n", "case", "pass", "threads", "median ms", "peak MB");
    for (cs = 0; cs < 4; cs++) {
        int cin = cases[cs][0], cout = cases[cs][1], n = B.m.n_vertices;
        int sx[2], sw[2], su[2], sc[1], sb[1];
        sf_params ps;
        sf_tensor *x, *w, *u, *c, *b;
        sf_tape t;
        sf_rng rng;
        float *dy = (float *)malloc(sizeof(float) * (size_t)n * cout);
        memset(&ps, 0, sizeof ps);
        sx[0] = n; sx[1] = cin; sw[0] = heads * cout; sw[1] = cin; su[0] = heads; su[1] = cin; sc[0] = heads; sb[0] = cout;
        sf_rng_seed(&rng, (uint64_t)cs, 0);
        x = sf_params_add(ctxp, &ps, "x", 2, sx);
        w = sf_params_add(ctxp, &ps, "w", 2, sw);
        u = sf_params_add(ctxp, &ps, "u", 2, su);
        c = sf_params_add(ctxp, &ps, "c", 1, sc);
        b = sf_params_add(ctxp, &ps, "b", 1, sb);
        if (!x || !w || !u || !c || !b || !dy) { fprintf(stderr, "shapeflow: %s\n", B.ctx.message); return EXIT_FAILED; }
        sf_init_normal(x, &rng, 0, 1); sf_init_xavier_uniform(w, &rng); sf_init_xavier_uniform(u, &rng);
        for (i = 0; i < n * cout; i++) dy[i] = sf_rng_uniform(&rng) - 0.5f;
        sf_tape_init(&t, ctxp);
        for (pass = 0; pass < 2; pass++) {
            for (r = 0; r <= repeat; r++) {
                double t0 = now_seconds();
                sf_tensor *y;
                sf_tape_reset(&t);
                t.no_grad = pass == 0;
                y = sf_feastconv(&t, x, &B.g, w, u, c, b);
                if (y && pass == 1) sf_backward_from(&t, y, dy);
                if (!y || t.error) { fprintf(stderr, "shapeflow: %s\n", B.ctx.message); return EXIT_FAILED; }
                if (r > 0) times[r - 1] = now_seconds() - t0;
            }
            {
                /* peak: the tape's arena (activations, saved tensors, gradients) plus the
                   context's scratch; parameters and their gradients are the same for any
                   implementation and left out */
                double peak = (double)(t.arena.peak + B.ctx.scratch_size) / (1024.0 * 1024.0);
                char name[16];
                snprintf(name, sizeof name, "%d-%d", cin, cout);
                if (json) printf("{\"bench\":\"feastconv\",\"case\":\"%s\",\"pass\":\"%s\",\"mesh\":\"%s\",\"vertices\":%d,\"heads\":%d,\"threads\":%d,\"median_ms\":%.4f,\"peak_mb\":%.2f}\n",
                                 name, pass ? "fwd+bwd" : "fwd", B.base, n, heads, B.threads, median_of(times, repeat) * 1e3, peak);
                else printf("%-8s %-8s %8d %12.3f %10.1f\n", name, pass ? "fwd+bwd" : "fwd", B.threads, median_of(times, repeat) * 1e3, peak);
                fflush(stdout);
            }
        }
        sf_tape_release(&t);
        sf_params_free(&ps);
        free(dy);
    }
    mesh_bench_release(&B);
    return EXIT_OK;
}

/* Every distinct convolution of F2-32 and F1-16: (kind, in, out, output grid). */
static const struct { int up, cin, cout, res; } conv_layers[] = {
    {0, 1, 32, 32}, {0, 32, 64, 16}, {0, 64, 128, 8}, {1, 128, 128, 8}, {0, 256, 3, 8}, {1, 256, 64, 16},
    {0, 131, 3, 16}, {1, 131, 32, 32}, {0, 67, 3, 32},                                /* F2-32 */
    {0, 1, 64, 16}, {1, 128, 64, 8}, {1, 64, 3, 16}                                   /* F1-16 */
};

/* Multiply-adds of one sample's forward pass through a layer of the network (up: 1/8). */
static double flow_layer_macs(const sf_flow_layer *l)
{
    double r3 = (double)l->res * l->res * l->res;
    if (l->kind == SF_FLOW_CONV) return (double)l->channels * l->in_channels * 125.0 * r3;
    if (l->kind == SF_FLOW_UPCONV) return (double)l->channels * l->in_channels * 125.0 * r3 / 8.0;
    if (l->kind == SF_FLOW_LINEAR) return (double)l->channels * l->in_channels;
    return 0.0;
}

static int bench_conv3d(int argc, char **argv)
{
    int threads = 1, repeat = 7, json = 0, batch = 1, i, r, pass, do_layers = 1, do_nets = 1;
    const char *only = NULL;   /* --net F2-32/infer: one network case */
    cli_progress progress;
    double cases_done = 0;
    const volatile sig_atomic_t *stop = cli_catch_stop();
    sf_context ctx = {SF_OK, {0}, NULL, NULL, NULL, 0, NULL, NULL, 0, 0};
    sf_thread_pool *pool = NULL;
    sf_tape t;
    double times[64];
    for (i = 2; i < argc; i++) {
        if (is_help(argv[i])) { fputs(bench_help, stdout); return EXIT_OK; }
        else if (strcmp(argv[i], "--json") == 0) json = 1;
        else if (strcmp(argv[i], "--layers") == 0) do_nets = 0;
        else if (strcmp(argv[i], "--nets") == 0) do_layers = 0;
        else if (strcmp(argv[i], "--net") == 0 && i + 1 < argc) { only = argv[++i]; do_layers = 0; }
        else if (strcmp(argv[i], "--threads") == 0 && i + 1 < argc) {
            if ((threads = parse_count(argv[++i])) < 0 || threads > 256) return usage_error("bench: bad --threads '%s'", argv[i]);
        } else if (strcmp(argv[i], "--batch") == 0 && i + 1 < argc) {
            if ((batch = parse_count(argv[++i])) < 0 || batch > 64) return usage_error("bench: bad --batch '%s'", argv[i]);
        } else if (strcmp(argv[i], "--repeat") == 0 && i + 1 < argc) {
            if ((repeat = parse_count(argv[++i])) < 0 || repeat > 63) return usage_error("bench: bad --repeat '%s'", argv[i]);
            if (repeat < 5) repeat = 5;
        } else return usage_error("bench conv3d: unknown option '%s'", argv[i]);
    }
    if (threads > 1) { pool = sf_thread_pool_create(threads); sf_context_set_thread_pool(&ctx, pool); }
    sf_tape_init(&t, &ctx);
    if (!json) printf("%-14s %-7s %-8s %6s %8s %12s %9s %9s\n", "case", "kind", "pass", "batch", "threads", "median ms", "GFLOP/s", "peak MB");
    cli_progress_start(&progress, "bench conv3d", (do_layers ? 2.0 * (double)(sizeof conv_layers / sizeof conv_layers[0]) : 0.0) + (do_nets ? (only ? 2.0 : 8.0) : 0.0), "cases");
    for (i = 0; do_layers && !*stop && i < (int)(sizeof conv_layers / sizeof conv_layers[0]); i++) {
        int up = conv_layers[i].up, cin = conv_layers[i].cin, cout = conv_layers[i].cout, res = conv_layers[i].res;
        int rin = up ? res / 2 : res, sx[5], sw[5], sy[5];
        sf_tensor *x, *w, *b, *dy;
        sf_rng rng;
        size_t q;
        double macs = (double)batch * cout * cin * 125.0 * res * res * res / (up ? 8.0 : 1.0);
        char name[32];
        sx[0] = batch; sx[1] = cin; sx[2] = sx[3] = sx[4] = rin;
        sw[0] = cout; sw[1] = cin; sw[2] = sw[3] = sw[4] = 5;
        sy[0] = batch; sy[1] = cout; sy[2] = sy[3] = sy[4] = res;
        x = sf_tensor_create(&ctx, 5, sx, cin > 1);   /* the first layer's input (voxels) needs no gradient */
        w = sf_tensor_create(&ctx, 5, sw, 1);
        b = sf_tensor_create(&ctx, 1, &cout, 1);
        dy = sf_tensor_create(&ctx, 5, sy, 0);
        if (!x || !w || !b || !dy) { fprintf(stderr, "shapeflow: %s\n", ctx.message); return EXIT_FAILED; }
        sf_rng_seed(&rng, (uint64_t)i, 0);
        for (q = 0; q < x->size; q++) x->data[q] = sf_rng_uniform(&rng) - 0.5f;
        for (q = 0; q < dy->size; q++) dy->data[q] = sf_rng_uniform(&rng) - 0.5f;
        sf_init_he_normal(w, &rng);
        snprintf(name, sizeof name, "%d-%d@%d", cin, cout, res);
        for (pass = 0; pass < 2; pass++) {
            double med;
            for (r = 0; r <= repeat; r++) {
                double t0 = now_seconds();
                sf_tensor *y;
                sf_tape_reset(&t);
                t.no_grad = pass == 0;
                y = up ? sf_upconv3d(&t, x, w, b) : sf_conv3d(&t, x, w, b);
                if (y && pass == 1) sf_backward_from(&t, y, dy->data);
                if (!y || t.error) { fprintf(stderr, "shapeflow: %s\n", ctx.message); return EXIT_FAILED; }
                if (r > 0) times[r - 1] = now_seconds() - t0;
            }
            med = median_of(times, repeat);
            {
                double gf = 2.0 * macs * (pass ? 3.0 : 1.0) / med * 1e-9, peak = (double)(t.arena.peak + ctx.scratch_size) / (1024.0 * 1024.0);
                if (json) printf("{\"bench\":\"conv3d\",\"case\":\"%s\",\"kind\":\"%s\",\"pass\":\"%s\",\"batch\":%d,\"threads\":%d,\"median_ms\":%.4f,\"gflops\":%.2f,\"peak_mb\":%.2f}\n",
                                 name, up ? "upconv" : "conv", pass ? "fwd+bwd" : "fwd", batch, threads, med * 1e3, gf, peak);
                else printf("%-14s %-7s %-8s %6d %8d %12.3f %9.1f %9.1f\n", name, up ? "upconv" : "conv", pass ? "fwd+bwd" : "fwd", batch, threads, med * 1e3, gf, peak);
                fflush(stdout);
                cli_progress_update(&progress, ++cases_done, name);
            }
        }
        t.no_grad = 0;
        sf_tape_release(&t);    /* each layer's arena from scratch: its own peak */
        sf_tape_init(&t, &ctx);
        sf_tensor_destroy(x); sf_tensor_destroy(w); sf_tensor_destroy(b); sf_tensor_destroy(dy);
    }
    /* whole networks: a training step (forward, loss, backward, Adam) at batch 1 and 8, and
       inference at batch 1; peak counts the tape, the scratch, the parameters with their
       gradients, the Adam state and the BatchNorm statistics */
    for (i = 0; do_nets && !*stop && i < 8; i++) {
        static const struct { sf_flow_arch arch; int train, batch; } nets[8] = {
            {SF_FLOW_F1_16, 1, 1}, {SF_FLOW_F1_16, 1, 8}, {SF_FLOW_F2_16, 1, 1}, {SF_FLOW_F2_16, 1, 8},
            {SF_FLOW_F2_32, 1, 1}, {SF_FLOW_F2_32, 1, 8}, {SF_FLOW_F1_16, 0, 1}, {SF_FLOW_F2_32, 0, 1}};
        sf_flownet net;
        sf_optimizer opt;
        sf_adam_options ao;
        sf_flownet_output out;
        sf_tensor *vox, *intent, *target, *loss;
        sf_rng rng;
        int n = nets[i].batch, R, sv[5], si[2], st[5], reps = n > 1 ? (repeat < 5 ? repeat : 5) : repeat, l;
        double macs = 0.0, med, held;
        size_t q;
        char name[32];
        snprintf(name, sizeof name, "%s/%s", sf_flow_arch_name(nets[i].arch), nets[i].train ? "train" : "infer");
        if (only && strcmp(only, name) != 0) continue;
        if (sf_flownet_init(&ctx, &net, nets[i].arch, NULL) != SF_OK) { fprintf(stderr, "shapeflow: %s\n", ctx.message); return EXIT_FAILED; }
        memset(&ao, 0, sizeof ao);
        ao.lr = 2e-4f; ao.beta1 = 0.5f; ao.beta2 = 0.999f;   /* the paper's */
        if (nets[i].train && sf_optimizer_init_adam(&ctx, &opt, &net.params, &ao) != SF_OK) { fprintf(stderr, "shapeflow: %s\n", ctx.message); return EXIT_FAILED; }
        R = net.res;
        sv[0] = n; sv[1] = 1; sv[2] = sv[3] = sv[4] = R;
        si[0] = n; si[1] = net.n_intentions;
        st[0] = n; st[1] = net.out_channels; st[2] = st[3] = st[4] = R;
        vox = sf_tensor_create(&ctx, 5, sv, 0);
        intent = sf_tensor_create(&ctx, 2, si, 0);
        target = sf_tensor_create(&ctx, 5, st, 0);
        if (!vox || !intent || !target) { fprintf(stderr, "shapeflow: %s\n", ctx.message); return EXIT_FAILED; }
        sf_rng_seed(&rng, (uint64_t)i, 1);
        for (q = 0; q < vox->size; q++) vox->data[q] = sf_rng_uniform(&rng) < 0.2f ? 1.0f : 0.0f;
        for (q = 0; q < intent->size; q++) intent->data[q] = 0.5f * (float)sf_rng_below(&rng, 3);
        for (q = 0; q < target->size; q++) target->data[q] = 0.1f * (sf_rng_uniform(&rng) - 0.5f);
        for (l = 0; l < net.n_layers; l++) macs += flow_layer_macs(&net.layers[l]) * n;
        for (r = 0; r <= reps; r++) {
            double t0 = now_seconds();
            sf_result res;
            sf_tape_reset(&t);
            t.no_grad = !nets[i].train;
            res = sf_flownet_forward(&t, &net, vox, intent, nets[i].train, &out);
            if (res == SF_OK && nets[i].train) {
                loss = sf_flownet_loss(&t, &net, &out, target);
                sf_params_clear_grad(&net.params);   /* as the PyTorch peer: zero_grad(set_to_none=True) */
                res = loss ? sf_backward(&t, loss) : t.error;
                if (res == SF_OK) sf_optimizer_step(&opt);
            }
            if (res != SF_OK) { fprintf(stderr, "shapeflow: %s\n", ctx.message); return EXIT_FAILED; }
            if (r > 0) times[r - 1] = now_seconds() - t0;
        }
        med = median_of(times, reps);
        held = (double)sf_params_num_values(&net.params) * (nets[i].train ? 4.0 : 1.0) + (double)sf_params_num_values(&net.buffers);
        {
            double gf = 2.0 * macs * (nets[i].train ? 3.0 : 1.0) / med * 1e-9;
            double peak = ((double)(t.arena.peak + ctx.scratch_size) + 4.0 * held) / (1024.0 * 1024.0);
            if (json) printf("{\"bench\":\"conv3d\",\"case\":\"%s\",\"batch\":%d,\"threads\":%d,\"median_ms\":%.4f,\"gflops\":%.2f,\"peak_mb\":%.1f}\n",
                             name, n, threads, med * 1e3, gf, peak);
            else printf("%-14s %-7s %-8s %6d %8d %12.3f %9.1f %9.1f\n", name, "net", nets[i].train ? "step" : "fwd", n, threads, med * 1e3, gf, peak);
            fflush(stdout);
            cli_progress_update(&progress, ++cases_done, name);
        }
        t.no_grad = 0;
        sf_tape_release(&t);    /* each network's arena from scratch: its own peak */
        sf_tape_init(&t, &ctx);
        if (nets[i].train) sf_optimizer_release(&opt);
        sf_flownet_free(&net);
        sf_tensor_destroy(vox); sf_tensor_destroy(intent); sf_tensor_destroy(target);
    }
    sf_tape_release(&t);
    cli_progress_end(&progress, cases_done, *stop ? "interrupted" : NULL);
    sf_thread_pool_destroy(pool);
    sf_context_release(&ctx);
    if (*stop) {   /* Ctrl-C: the finished cases are printed above */
        fprintf(stderr, "shapeflow: bench conv3d interrupted after %.0f cases\n", cases_done);
        return EXIT_FAILED;
    }
    return EXIT_OK;
}

/* ------------------------------------------------------------------------------ bench voxel, ffd, scan */
/* What the geometry benchmarks share: a mesh of at least 100k triangles (the given one,
   midpoint-subdivided until it is that large, or a bumpy sphere of 100,352 triangles built
   here), a smooth random flow, the options. */
typedef struct geo_bench {
    const char *name, *dump;
    int threads, repeat, json;
    sf_context ctx;
    sf_thread_pool *pool;
    sf_mesh m;
} geo_bench;

static int geo_bench_setup(geo_bench *b, int argc, char **argv, const char *who)
{
    const char *path = NULL;
    int i, rc;
    memset(b, 0, sizeof *b);
    if ((rc = bench_parse(argc, argv, who, &path, &b->dump, &b->threads, &b->repeat, &b->json)) >= 0) return rc;
    if (path) {
        if (!load_mesh_or_fail(&b->ctx, path, &b->m, NULL)) return EXIT_FAILED;
        if (b->m.n_faces == 0) { fprintf(stderr, "shapeflow: bench %s: %s has no faces\n", who, path); return EXIT_FAILED; }
        while (b->m.n_faces < 100000)
            if (sf_mesh_subdivide(&b->ctx, &b->m) != SF_OK) return fail_ctx(&b->ctx);
        b->name = strrchr(path, '/');
        b->name = b->name ? b->name + 1 : path;
    } else {
        /* rings x segments UV sphere, radius modulated by a few low-frequency bumps */
        int rings = 197, segs = 256, nv = (rings - 1) * segs + 2, nf = 2 * segs * (rings - 1), r, s, f = 0;
        if (sf_mesh_alloc(&b->ctx, &b->m, nv, nf, 0, 0) != SF_OK) return fail_ctx(&b->ctx);
        for (i = 0; i < nv; i++) {
            double th = i == 0 ? 0 : i == nv - 1 ? 3.14159265358979 : 3.14159265358979 * ((i - 1) / segs + 1) / rings;
            double ph = i == 0 || i == nv - 1 ? 0 : 2 * 3.14159265358979 * ((i - 1) % segs) / segs;
            double rad = 1 + 0.15 * sin(3 * th) * cos(4 * ph) + 0.08 * cos(7 * ph + 2 * th);
            b->m.positions[3 * i] = (float)(rad * sin(th) * cos(ph));
            b->m.positions[3 * i + 1] = (float)(rad * sin(th) * sin(ph));
            b->m.positions[3 * i + 2] = (float)(rad * cos(th));
        }
        for (s = 0; s < segs; s++) {
            int32_t *t = b->m.faces + 3 * f++;
            t[0] = 0; t[1] = 1 + s; t[2] = 1 + (s + 1) % segs;
            t = b->m.faces + 3 * f++;
            t[0] = nv - 1; t[1] = 1 + (rings - 2) * segs + (s + 1) % segs; t[2] = 1 + (rings - 2) * segs + s;
        }
        for (r = 0; r < rings - 2; r++)
            for (s = 0; s < segs; s++) {
                int a = 1 + r * segs + s, c = 1 + r * segs + (s + 1) % segs;
                int32_t *t = b->m.faces + 3 * f++;
                t[0] = a; t[1] = a + segs; t[2] = c;
                t = b->m.faces + 3 * f++;
                t[0] = c; t[1] = a + segs; t[2] = c + segs;
            }
        b->name = "bumpy-sphere";
    }
    if (b->threads > 1) { b->pool = sf_thread_pool_create(b->threads); sf_context_set_thread_pool(&b->ctx, b->pool); }
    return -1;
}

static void geo_bench_release(geo_bench *b)
{
    sf_mesh_free(&b->m);
    sf_thread_pool_destroy(b->pool);
    sf_context_release(&b->ctx);
}


/* ------------------------------------------------------------------------------ bench render */
static int png_count(void *user, const void *data, size_t size) { (void)data; *(size_t *)user += size; return 0; }

static int bench_render(int argc, char **argv)
{
    static const struct { const char *name; int ss, flat, points; } cases[] = {
        {"smooth-ss1", 1, 0, 0}, {"flat-ss2", 2, 1, 0}, {"points-ss2", 2, 0, 1}, {"smooth-ss2", 2, 0, 0}};   /* the last one's picture goes to the PNG case */
    geo_bench b;
    int rc = geo_bench_setup(&b, argc, argv, "render"), c, r;
    double times[64], first = 0.0;
    sf_image img;
    memset(&img, 0, sizeof img);
    if (rc >= 0) return rc;
    if (b.threads > 1 && !b.json) printf("(the rasterizer runs on one thread; --threads is ignored)\n");
    if (!b.json) printf("%-12s %-12s %8s %10s %12s %12s\n", "case", "mesh", "faces", "size", "first ms", "median ms");
    for (c = 0; c < (int)(sizeof cases / sizeof cases[0]); c++) {
        sf_render_options o;
        memset(&o, 0, sizeof o);
        o.width = 1024; o.height = 768;
        o.supersample = cases[c].ss;
        o.shading = cases[c].flat ? SF_SHADE_FLAT : SF_SHADE_SMOOTH;
        o.point_cloud = cases[c].points;
        for (r = 0; r <= b.repeat; r++) {
            double t0 = now_seconds();
            sf_image_free(&img);
            if (sf_render(&b.ctx, &b.m, &o, &img) != SF_OK) { fprintf(stderr, "shapeflow: %s\n", b.ctx.message); geo_bench_release(&b); return EXIT_FAILED; }
            if (r == 0) first = now_seconds() - t0; else times[r - 1] = now_seconds() - t0;
        }
        if (b.json) printf("{\"bench\":\"render\",\"case\":\"%s\",\"mesh\":\"%s\",\"faces\":%d,\"width\":1024,\"height\":768,\"first_ms\":%.2f,\"median_ms\":%.2f}\n",
                           cases[c].name, b.name, b.m.n_faces, 1e3 * first, 1e3 * median_of(times, b.repeat));
        else printf("%-12s %-12s %8d %10s %12.2f %12.2f\n", cases[c].name, b.name, b.m.n_faces, "1024x768", 1e3 * first, 1e3 * median_of(times, b.repeat));
        fflush(stdout);
    }
    /* the PNG of the last picture (the smooth-shaded shape on white) */
    {
        size_t bytes = 0;
        for (r = 0; r <= b.repeat; r++) {
            double t0 = now_seconds();
            bytes = 0;
            if (sf_image_png_to_func(&b.ctx, &img, png_count, &bytes) != SF_OK) { fprintf(stderr, "shapeflow: %s\n", b.ctx.message); break; }
            if (r > 0) times[r - 1] = now_seconds() - t0;
        }
        if (b.json) printf("{\"bench\":\"render\",\"case\":\"png\",\"width\":1024,\"height\":768,\"bytes\":%lu,\"ratio\":%.2f,\"median_ms\":%.2f}\n",
                           (unsigned long)bytes, (double)(1024 * 768 * 3) / (double)bytes, 1e3 * median_of(times, b.repeat));
        else printf("%-12s %-12s %8s %10s %12s %12.2f   (%lu bytes, %.1fx smaller than raw)\n", "png", "", "", "1024x768", "",
                    1e3 * median_of(times, b.repeat), (unsigned long)bytes, (double)(1024 * 768 * 3) / (double)bytes);
    }
    if (b.dump) {
        char path[4096];
        snprintf(path, sizeof path, "%s/render.png", b.dump);
        if (sf_image_save_png(&b.ctx, path, &img) != SF_OK) fprintf(stderr, "shapeflow: %s\n", b.ctx.message);
    }
    sf_image_free(&img);
    geo_bench_release(&b);
    return EXIT_OK;
}

/* Appends a float32 tensor to the dump (copies the data, which may be temporary). */
typedef struct dump_set { sf_st_write_item items[16]; float *owned[16]; int shapes[16][4]; int n; } dump_set;
static void dump_add(dump_set *d, const char *name, const float *data, size_t count, int ndim, const int *shape)
{
    if (d->n >= 16) return;
    d->owned[d->n] = (float *)malloc(sizeof(float) * (count ? count : 1));
    if (!d->owned[d->n]) return;
    memcpy(d->owned[d->n], data, sizeof(float) * count);
    memcpy(d->shapes[d->n], shape, sizeof(int) * (size_t)ndim);
    d->items[d->n].name = name;
    d->items[d->n].data = d->owned[d->n];
    d->items[d->n].ndim = ndim;
    d->items[d->n].shape = d->shapes[d->n];
    d->n++;
}
static int dump_write(geo_bench *B, dump_set *d, const char *file, const char *const *meta, int n_meta)
{
    char path[4096];
    int i, rc = 1;
    snprintf(path, sizeof path, "%s/%s", B->dump, file);
    if (sf_safetensors_write_file(&B->ctx, path, d->items, d->n, meta, n_meta) != SF_OK) { fprintf(stderr, "shapeflow: %s\n", B->ctx.message); rc = 0; }
    for (i = 0; i < d->n; i++) free(d->owned[i]);
    d->n = 0;
    return rc;
}
static void dump_mesh(dump_set *d, const sf_mesh *m)
{
    float *faces = (float *)malloc(sizeof(float) * 3 * (size_t)m->n_faces);
    int sv[2], sf[2], i;
    if (!faces) return;
    for (i = 0; i < 3 * m->n_faces; i++) faces[i] = (float)m->faces[i];   /* exact below 2^24 */
    sv[0] = m->n_vertices; sv[1] = 3; sf[0] = m->n_faces; sf[1] = 3;
    dump_add(d, "positions", m->positions, 3 * (size_t)m->n_vertices, 2, sv);
    dump_add(d, "faces", faces, 3 * (size_t)m->n_faces, 2, sf);
    free(faces);
}

static int bench_voxel(int argc, char **argv)
{
    geo_bench B;
    int rc = geo_bench_setup(&B, argc, argv, "voxel"), res, fill, r;
    double times[64];
    dump_set d;
    if (rc >= 0) return rc;
    memset(&d, 0, sizeof d);
    if (B.dump) dump_mesh(&d, &B.m);
    if (!B.json) printf("%-12s %-16s %10s %8s %12s %10s\n", "case", "mesh", "triangles", "threads", "median ms", "occupied");
    for (res = 32; res <= 64; res *= 2)
        for (fill = 0; fill < 2; fill++) {
            sf_voxelize_options o;
            sf_voxel_grid g;
            char name[32];
            size_t occ = 0;
            memset(&o, 0, sizeof o);
            o.res = res;
            o.fill = fill;
            for (r = 0; r <= B.repeat; r++) {
                double t0 = now_seconds();
                if (sf_voxelize_mesh(&B.ctx, &B.m, &o, &g) != SF_OK) return fail_ctx(&B.ctx);
                if (r > 0) times[r - 1] = now_seconds() - t0;
                if (r < B.repeat) sf_voxel_grid_free(&g);
            }
            occ = sf_voxel_count(&g);
            snprintf(name, sizeof name, "%s@%d", fill ? "solid" : "surface", res);
            if (B.json) printf("{\"bench\":\"voxel\",\"case\":\"%s\",\"mesh\":\"%s\",\"triangles\":%d,\"threads\":%d,\"median_ms\":%.4f,\"occupied\":%lu}\n",
                               name, B.name, B.m.n_faces, B.threads, median_of(times, B.repeat) * 1e3, (unsigned long)occ);
            else printf("%-12s %-16s %10d %8d %12.3f %10lu\n", name, B.name, B.m.n_faces, B.threads, median_of(times, B.repeat) * 1e3, (unsigned long)occ);
            fflush(stdout);
            if (B.dump) {
                int shape[3];
                float *v = (float *)malloc(sizeof(float) * (size_t)res * res * res);
                static const char *names[4] = {"surface32", "solid32", "surface64", "solid64"};
                shape[0] = shape[1] = shape[2] = res;
                if (v) { sf_voxel_grid_to_floats(&g, v); dump_add(&d, names[(res == 64) * 2 + fill], v, (size_t)res * res * res, 3, shape); free(v); }
            }
            sf_voxel_grid_free(&g);
        }
    if (B.dump && !dump_write(&B, &d, "voxel.safetensors", NULL, 0)) return EXIT_FAILED;
    geo_bench_release(&B);
    return EXIT_OK;
}

/* A smooth random flow on the lattice: a few sines, amplitude ~ 2 voxels. */
static void smooth_flow(sf_flow_field *f, uint64_t seed)
{
    sf_rng rng;
    double a[3][3], ph[3];
    int i, c, R = f->res;
    sf_rng_seed(&rng, seed, 0);
    for (c = 0; c < 3; c++) { ph[c] = 6.28 * sf_rng_uniform(&rng); for (i = 0; i < 3; i++) a[c][i] = 1 + 3 * sf_rng_uniform(&rng); }
    for (i = 0; i < R * R * R; i++) {
        double x = (i / (R * R)) / (double)R, y = (i / R % R) / (double)R, z = (i % R) / (double)R;
        for (c = 0; c < 3; c++) f->v[3 * i + c] = (float)(2.0 / R * (f->cube.hi[0] - f->cube.lo[0]) * sin(a[c][0] * x + a[c][1] * y + a[c][2] * z + ph[c]));
    }
}

static int bench_ffd(int argc, char **argv)
{
    geo_bench B;
    int rc = geo_bench_setup(&B, argc, argv, "ffd"), r, b, n = 1000000, nfit = 20000, res = 32;
    double times[64];
    sf_cube cube;
    sf_surface_sample *ss;
    float *p, *q;
    sf_rng rng;
    dump_set d;
    char lo[64], hi[64];
    const char *meta[6];
    if (rc >= 0) return rc;
    memset(&d, 0, sizeof d);
    ss = (sf_surface_sample *)malloc(sizeof *ss * (size_t)n);
    p = (float *)malloc(sizeof(float) * 3 * (size_t)n);
    q = (float *)malloc(sizeof(float) * 3 * (size_t)n);
    if (!ss || !p || !q) { fprintf(stderr, "shapeflow: bench ffd: out of memory\n"); return EXIT_FAILED; }
    sf_rng_seed(&rng, 42, 0);
    if (sf_shape_cube(&B.ctx, B.m.positions, B.m.n_vertices, 0, &cube) != SF_OK ||
        sf_mesh_sample_surface(&B.ctx, &B.m, n, &rng, ss) != SF_OK) return fail_ctx(&B.ctx);
    for (r = 0; r < n; r++) memcpy(p + 3 * (size_t)r, ss[r].point, sizeof(float) * 3);
    snprintf(lo, sizeof lo, "%.9g,%.9g,%.9g", cube.lo[0], cube.lo[1], cube.lo[2]);
    snprintf(hi, sizeof hi, "%.9g,%.9g,%.9g", cube.hi[0], cube.hi[1], cube.hi[2]);
    meta[0] = "lo"; meta[1] = lo; meta[2] = "hi"; meta[3] = hi; meta[4] = "basis"; meta[5] = "";
    if (!B.json) printf("%-22s %10s %8s %12s %12s  %s\n", "case", "points", "threads", "median ms", "Mpoints/s", "");
    for (b = 0; b < 2; b++) {
        sf_flow_field f, g;
        sf_ffd_fit_report rep;
        char name[48];
        double med;
        int shp[4] = {res, res, res, 3}, sp[2] = {n, 3};
        if (sf_flow_field_alloc(&B.ctx, &f, res, &cube, (sf_ffd_basis)b) != SF_OK) return fail_ctx(&B.ctx);
        smooth_flow(&f, 7);
        for (r = 0; r <= B.repeat; r++) {
            double t0 = now_seconds();
            if (sf_ffd_apply(&B.ctx, &f, p, n, q) != SF_OK) return fail_ctx(&B.ctx);
            if (r > 0) times[r - 1] = now_seconds() - t0;
        }
        med = median_of(times, B.repeat);
        snprintf(name, sizeof name, "apply-%s@%d", sf_ffd_basis_name(f.basis), res);
        if (B.json) printf("{\"bench\":\"ffd\",\"case\":\"%s\",\"mesh\":\"%s\",\"points\":%d,\"threads\":%d,\"median_ms\":%.4f,\"mpoints_per_s\":%.2f}\n",
                           name, B.name, n, B.threads, med * 1e3, n / med * 1e-6);
        else printf("%-22s %10d %8d %12.3f %12.2f\n", name, n, B.threads, med * 1e3, n / med * 1e-6);
        fflush(stdout);
        /* fitting: 20k of the points and their deformed places; recovers the flow where touched */
        if (sf_flow_field_alloc(&B.ctx, &g, res, &cube, (sf_ffd_basis)b) != SF_OK) return fail_ctx(&B.ctx);
        for (r = 0; r <= B.repeat; r++) {
            double t0 = now_seconds();
            if (sf_ffd_fit(&B.ctx, &g, p, q, nfit, NULL, &rep) != SF_OK) return fail_ctx(&B.ctx);
            if (r > 0) times[r - 1] = now_seconds() - t0;
        }
        med = median_of(times, B.repeat);
        snprintf(name, sizeof name, "fit-%s@%d", sf_ffd_basis_name(f.basis), res);
        if (B.json) printf("{\"bench\":\"ffd\",\"case\":\"%s\",\"mesh\":\"%s\",\"points\":%d,\"threads\":%d,\"median_ms\":%.4f,\"iterations\":%d,\"rms_residual\":%.3g,\"rms_displacement\":%.3g}\n",
                           name, B.name, nfit, B.threads, med * 1e3, rep.iterations, rep.rms_residual, rep.rms_target);
        else printf("%-22s %10d %8d %12.3f %12s  %d CG iterations, residual rms %.2e of %.2e\n", name, nfit, B.threads, med * 1e3, "",
                    rep.iterations, rep.rms_residual, rep.rms_target);
        fflush(stdout);
        if (B.dump) {
            char file[32];
            dump_add(&d, "points", p, 3 * (size_t)n, 2, sp);
            dump_add(&d, "flow", f.v, (size_t)res * res * res * 3, 4, shp);
            dump_add(&d, "deformed", q, 3 * (size_t)n, 2, sp);
            meta[5] = sf_ffd_basis_name(f.basis);
            snprintf(file, sizeof file, "ffd_%s.safetensors", meta[5]);
            if (!dump_write(&B, &d, file, meta, 3)) return EXIT_FAILED;
        }
        sf_flow_field_free(&f);
        sf_flow_field_free(&g);
    }
    free(ss); free(p); free(q);
    geo_bench_release(&B);
    return EXIT_OK;
}

static int bench_scan(int argc, char **argv)
{
    geo_bench B;
    int rc = geo_bench_setup(&B, argc, argv, "scan"), r, hits = 0;
    double times[64], med;
    sf_bvh bvh;
    sf_cube cube;
    sf_scan_options o;
    sf_scan s;
    if (rc >= 0) return rc;
    if (!B.json) printf("%-14s %-16s %10s %8s %12s %12s %8s\n", "case", "mesh", "triangles", "threads", "median ms", "Mrays/s", "hits");
    for (r = 0; r <= B.repeat; r++) {
        double t0 = now_seconds();
        if (sf_bvh_build(&B.ctx, &B.m, &bvh) != SF_OK) return fail_ctx(&B.ctx);
        if (r > 0) times[r - 1] = now_seconds() - t0;
        if (r < B.repeat) sf_bvh_free(&bvh);
    }
    med = median_of(times, B.repeat);
    if (B.json) printf("{\"bench\":\"scan\",\"case\":\"bvh-build\",\"mesh\":\"%s\",\"triangles\":%d,\"threads\":%d,\"median_ms\":%.4f,\"nodes\":%d}\n",
                       B.name, B.m.n_faces, B.threads, med * 1e3, bvh.n_nodes);
    else printf("%-14s %-16s %10d %8d %12.3f %12s %8s\n", "bvh-build", B.name, B.m.n_faces, B.threads, med * 1e3, "", "");
    memset(&o, 0, sizeof o);
    if (sf_shape_cube(&B.ctx, B.m.positions, B.m.n_vertices, 0, &cube) != SF_OK) return fail_ctx(&B.ctx);
    {
        /* a fixed view from the front-right-above, the shape filling most of the image */
        double rad = 0.5 * (cube.hi[0] - cube.lo[0]);
        int k;
        for (k = 0; k < 3; k++) o.camera.target[k] = 0.5f * (cube.lo[k] + cube.hi[k]);
        o.camera.position[0] = o.camera.target[0] + (float)(1.2 * rad);
        o.camera.position[1] = o.camera.target[1] + (float)(0.9 * rad);
        o.camera.position[2] = o.camera.target[2] + (float)(2.0 * rad);
    }
    for (r = 0; r <= B.repeat; r++) {
        double t0 = now_seconds();
        if (sf_depth_scan(&B.ctx, &bvh, &B.m, &o, &s) != SF_OK) return fail_ctx(&B.ctx);
        if (r > 0) times[r - 1] = now_seconds() - t0;
        hits = s.n_points;
        sf_scan_free(&s);
    }
    med = median_of(times, B.repeat);
    if (B.json) printf("{\"bench\":\"scan\",\"case\":\"scan-640x480\",\"mesh\":\"%s\",\"triangles\":%d,\"threads\":%d,\"median_ms\":%.4f,\"mrays_per_s\":%.3f,\"hits\":%d}\n",
                       B.name, B.m.n_faces, B.threads, med * 1e3, 640 * 480 / med * 1e-6, hits);
    else printf("%-14s %-16s %10d %8d %12.3f %12.3f %8d\n", "scan-640x480", B.name, B.m.n_faces, B.threads, med * 1e3, 640 * 480 / med * 1e-6, hits);
    sf_bvh_free(&bvh);
    geo_bench_release(&B);
    return EXIT_OK;
}


/* bench trainer: the loop's own cost. F1-16 at batch B: the bare step of bench conv3d (batch
   fill, forward, loss, backward, Adam) against the same step run by sf_trainer (with its
   progress callback, a JSON-lines log to memory, non-finite checks), rounds interleaved. */
typedef struct trainer_bench {
    sf_flownet net;
    sf_tensor *vox, *intent, *target;
    sf_flownet_output out;
    double last, times[64];
    int n_times;
    size_t log_bytes;
} trainer_bench;

static void trainer_bench_fill(trainer_bench *B, uint64_t seed)
{
    sf_rng rng;
    size_t q;
    sf_rng_seed(&rng, seed, 0);
    for (q = 0; q < B->vox->size; q++) B->vox->data[q] = sf_rng_uniform(&rng) < 0.2f ? 1.0f : 0.0f;
    for (q = 0; q < B->intent->size; q++) B->intent->data[q] = 0.5f * (float)sf_rng_below(&rng, 3);
    for (q = 0; q < B->target->size; q++) B->target->data[q] = 0.1f * (sf_rng_uniform(&rng) - 0.5f);
}
static sf_result trainer_bench_batch(void *user, sf_context *ctx, const sf_train_batch *b)
{
    (void)ctx;
    trainer_bench_fill((trainer_bench *)user, b->seed);
    return SF_OK;
}
static sf_tensor *trainer_bench_loss(void *user, sf_tape *t, const sf_train_batch *b, sf_train_metrics *m)
{
    trainer_bench *B = (trainer_bench *)user;
    (void)b; (void)m;
    if (sf_flownet_forward(t, &B->net, B->vox, B->intent, 1, &B->out) != SF_OK) return NULL;
    return sf_flownet_loss(t, &B->net, &B->out, B->target);
}
static int trainer_bench_progress(void *user, const sf_train_progress *p)
{
    trainer_bench *B = (trainer_bench *)user;
    double now = now_seconds();
    (void)p;
    if (B->n_times < 64) B->times[B->n_times++] = now - B->last;
    B->last = now;
    return 0;
}
static int trainer_bench_log(void *user, const void *data, size_t size)
{
    (void)data;
    ((trainer_bench *)user)->log_bytes += size;
    return 0;
}

/* The loop alone: a one-value model (loss w^2), so that nearly all of a step is the loop's own
   work (batch and loss callbacks, checks, the log line, progress); the bare loop runs the same
   tape, backward and Adam. */
typedef struct tiny_model { sf_tensor *w; long progress_calls; size_t log_bytes; } tiny_model;
static sf_result tiny_batch(void *user, sf_context *ctx, const sf_train_batch *b) { (void)user; (void)ctx; (void)b; return SF_OK; }
static sf_tensor *tiny_loss(void *user, sf_tape *t, const sf_train_batch *b, sf_train_metrics *m)
{
    tiny_model *tm = (tiny_model *)user;
    sf_tensor *l = sf_sum(t, sf_square(t, tm->w));
    (void)b;
    if (l) sf_train_metric(m, "w", tm->w->data[0]);
    return l;
}
static int tiny_progress(void *user, const sf_train_progress *p) { (void)p; ((tiny_model *)user)->progress_calls++; return 0; }
static int tiny_log(void *user, const void *data, size_t size) { (void)data; ((tiny_model *)user)->log_bytes += size; return 0; }

/* seconds per step, bare and in sf_trainer (every step logged) */
static int trainer_loop_alone(int steps, double *bare_s, double *trainer_s)
{
    sf_context ctx = {SF_OK, {0}, NULL, NULL, NULL, 0, NULL, NULL, 0, 0};
    sf_params ps = {0, 0, NULL, NULL};
    int shape[1] = {1}, k, ok = 1;
    tiny_model tm;
    sf_optimizer opt;
    sf_adam_options ao;
    sf_trainer tr;
    sf_trainer_options o;
    sf_tape t;
    double t0;
    memset(&tm, 0, sizeof tm);
    tm.w = sf_params_add(&ctx, &ps, "w", 1, shape);
    memset(&ao, 0, sizeof ao);
    if (!tm.w || sf_optimizer_init_adam(&ctx, &opt, &ps, &ao) != SF_OK) return 0;
    sf_tape_init(&t, &ctx);
    tm.w->data[0] = 1.0f;
    t0 = now_seconds();
    for (k = 0; k < steps && ok; k++) {
        sf_tensor *l;
        sf_tape_reset(&t);
        l = sf_sum(&t, sf_square(&t, tm.w));
        sf_params_clear_grad(&ps);
        ok = l && sf_backward(&t, l) == SF_OK;
        sf_optimizer_step(&opt);
    }
    *bare_s = (now_seconds() - t0) / steps;
    memset(&o, 0, sizeof o);
    o.params = &ps; o.batch = tiny_batch; o.loss = tiny_loss; o.progress = tiny_progress;
    o.log = tiny_log; o.log_user = &tm; o.user = &tm;
    o.steps_per_epoch = 1000; o.max_steps = steps;
    tm.w->data[0] = 1.0f;
    if (ok && sf_trainer_init(&ctx, &tr, &o) == SF_OK) {
        t0 = now_seconds();
        ok = sf_trainer_run(&tr) == SF_OK && tm.progress_calls == steps && tm.log_bytes > 0;
        *trainer_s = (now_seconds() - t0) / steps;
        sf_trainer_release(&tr);
    } else ok = 0;
    sf_tape_release(&t);
    sf_optimizer_release(&opt);
    sf_params_free(&ps);
    sf_context_release(&ctx);
    return ok;
}

static int bench_trainer(int argc, char **argv)
{
    int threads = 1, repeat = 7, json = 0, batch = 8, i, round;
    sf_context ctx = {SF_OK, {0}, NULL, NULL, NULL, 0, NULL, NULL, 0, 0};
    sf_thread_pool *pool = NULL;
    static trainer_bench B;
    sf_trainer tr;
    sf_trainer_options o;
    sf_optimizer opt;
    sf_adam_options ao;
    sf_tape t;
    double bare[64], looped[64], med_bare, med_loop;
    int sv[5], si[2], n_bare = 0;
    for (i = 2; i < argc; i++) {
        if (is_help(argv[i])) { fputs(bench_help, stdout); return EXIT_OK; }
        else if (strcmp(argv[i], "--json") == 0) json = 1;
        else if (strcmp(argv[i], "--threads") == 0 && i + 1 < argc) {
            if ((threads = parse_count(argv[++i])) < 0 || threads > 256) return usage_error("bench: bad --threads '%s'", argv[i]);
        } else if (strcmp(argv[i], "--batch") == 0 && i + 1 < argc) {
            if ((batch = parse_count(argv[++i])) < 0 || batch > 64) return usage_error("bench: bad --batch '%s'", argv[i]);
        } else if (strcmp(argv[i], "--repeat") == 0 && i + 1 < argc) {
            if ((repeat = parse_count(argv[++i])) < 0 || repeat > 30) return usage_error("bench: bad --repeat '%s'", argv[i]);
            if (repeat < 5) repeat = 5;
        } else return usage_error("bench trainer: unknown option '%s'", argv[i]);
    }
    if (threads > 1) { pool = sf_thread_pool_create(threads); sf_context_set_thread_pool(&ctx, pool); }
    if (sf_flownet_init(&ctx, &B.net, SF_FLOW_F1_16, NULL) != SF_OK) { fprintf(stderr, "shapeflow: %s\n", ctx.message); return EXIT_FAILED; }
    sv[0] = batch; sv[1] = 1; sv[2] = sv[3] = sv[4] = B.net.res;
    si[0] = batch; si[1] = B.net.n_intentions;
    B.vox = sf_tensor_create(&ctx, 5, sv, 0);
    B.intent = sf_tensor_create(&ctx, 2, si, 0);
    sv[1] = 3;
    B.target = sf_tensor_create(&ctx, 5, sv, 0);
    memset(&ao, 0, sizeof ao);
    ao.lr = 2e-4f; ao.beta1 = 0.5f; ao.beta2 = 0.999f;
    memset(&o, 0, sizeof o);
    o.params = &B.net.params;
    o.buffers = &B.net.buffers;
    o.batch = trainer_bench_batch;
    o.loss = trainer_bench_loss;
    o.progress = trainer_bench_progress;
    o.log = trainer_bench_log;
    o.log_user = &B;
    o.user = &B;
    o.steps_per_epoch = 1000;
    o.batch_size = batch;
    o.max_steps = 1;
    o.adam = ao;
    if (!B.vox || !B.intent || !B.target || sf_optimizer_init_adam(&ctx, &opt, &B.net.params, &ao) != SF_OK ||
        sf_trainer_init(&ctx, &tr, &o) != SF_OK) { fprintf(stderr, "shapeflow: %s\n", ctx.message); return EXIT_FAILED; }
    sf_tape_init(&t, &ctx);
    /* warm-up of both (first touch of every buffer), then interleaved rounds of one step each */
    for (round = 0; round <= repeat; round++) {
        double t0 = now_seconds();
        sf_result r;
        trainer_bench_fill(&B, (uint64_t)round);
        sf_tape_reset(&t);
        r = sf_flownet_forward(&t, &B.net, B.vox, B.intent, 1, &B.out);
        if (r == SF_OK) {
            sf_tensor *loss = sf_flownet_loss(&t, &B.net, &B.out, B.target);
            sf_params_clear_grad(&B.net.params);
            r = loss ? sf_backward(&t, loss) : t.error;
            if (r == SF_OK) sf_optimizer_step(&opt);
        }
        if (r != SF_OK) { fprintf(stderr, "shapeflow: %s\n", ctx.message); return EXIT_FAILED; }
        if (round > 0) bare[n_bare++] = now_seconds() - t0;
        tr.opts.max_steps = tr.step + 1;
        B.last = now_seconds();
        if (sf_trainer_run(&tr) != SF_OK) { fprintf(stderr, "shapeflow: %s\n", ctx.message); return EXIT_FAILED; }
        if (round == 0) B.n_times = 0;
    }
    for (i = 0; i < B.n_times; i++) looped[i] = B.times[i];
    med_bare = median_of(bare, n_bare);
    med_loop = median_of(looped, B.n_times);
    if (json) printf("{\"bench\":\"trainer\",\"net\":\"F1-16\",\"batch\":%d,\"threads\":%d,\"bare_ms\":%.3f,\"trainer_ms\":%.3f,\"overhead_pct\":%.2f}\n",
                     batch, threads, 1e3 * med_bare, 1e3 * med_loop, 100.0 * (med_loop / med_bare - 1.0));
    else printf("F1-16 training step, batch %d, %d thread(s): bare loop %.1f ms, sf_trainer %.1f ms (median of %d each, interleaved): overhead %+.2f%%\n",
                batch, threads, 1e3 * med_bare, 1e3 * med_loop, n_bare, 100.0 * (med_loop / med_bare - 1.0));
    {
        /* the loop's own work, where it is all there is: the difference per step, against the step above */
        double bare_s = 0, loop_s = 0, best = 1e30;
        int k;
        for (k = 0; k < 5; k++)
            if (trainer_loop_alone(20000, &bare_s, &loop_s) && loop_s - bare_s < best) best = loop_s - bare_s;
        if (json) printf("{\"bench\":\"trainer\",\"case\":\"loop-alone\",\"steps\":20000,\"overhead_us\":%.3f,\"pct_of_f1_16_step\":%.4f}\n",
                         1e6 * best, 100.0 * best / med_bare);
        else printf("the loop's own work (a one-value model, every step logged; least of 5 runs of 20000 steps): %.2f us a step = %.4f%% of the F1-16 step\n",
                    1e6 * best, 100.0 * best / med_bare);
    }
    sf_tape_release(&t);
    sf_trainer_release(&tr);
    sf_optimizer_release(&opt);
    sf_flownet_free(&B.net);
    sf_tensor_destroy(B.vox); sf_tensor_destroy(B.intent); sf_tensor_destroy(B.target);
    sf_context_release(&ctx);
    if (pool) sf_thread_pool_destroy(pool);
    return EXIT_OK;
}

static int cmd_bench(int argc, char **argv)
{
    cli_progress progress;
    int threads = 1, repeat = 7, json = 0, i, n_sizes = 4, s;
    int sizes[16] = {256, 512, 1024, 2048};
    sf_context ctx = {SF_OK, {0}, NULL, NULL, NULL, 0, NULL, NULL, 0, 0};
    sf_thread_pool *pool = NULL;
    if (argc < 2 || is_help(argv[1])) { fputs(bench_help, argc < 2 ? stderr : stdout); return argc < 2 ? EXIT_USAGE : EXIT_OK; }
#ifdef __GLIBC__
    mallopt(M_MMAP_MAX, 0);                  /* keep freed memory: no page faults between runs */
    mallopt(M_TRIM_THRESHOLD, 1 << 30);
#endif
    if (strcmp(argv[1], "patches") == 0) return bench_patches(argc, argv);
    if (strcmp(argv[1], "feastconv") == 0) return bench_feastconv(argc, argv);
    if (strcmp(argv[1], "conv3d") == 0) return bench_conv3d(argc, argv);
    if (strcmp(argv[1], "voxel") == 0) return bench_voxel(argc, argv);
    if (strcmp(argv[1], "ffd") == 0) return bench_ffd(argc, argv);
    if (strcmp(argv[1], "scan") == 0) return bench_scan(argc, argv);
    if (strcmp(argv[1], "trainer") == 0) return bench_trainer(argc, argv);
    if (strcmp(argv[1], "render") == 0) return bench_render(argc, argv);
    if (strcmp(argv[1], "dataset") == 0) return bench_dataset(argc, argv);
    if (strcmp(argv[1], "deform") == 0) return bench_deform(argc, argv);
    if (strcmp(argv[1], "matmul") != 0) return usage_error("bench: unknown benchmark '%s' (have: matmul, patches, feastconv, conv3d, voxel, ffd, scan, trainer, render, dataset, deform)", argv[1]);
    for (i = 2; i < argc; i++) {
        if (is_help(argv[i])) { fputs(bench_help, stdout); return EXIT_OK; }
        else if (strcmp(argv[i], "--json") == 0) json = 1;
        else if (strcmp(argv[i], "--threads") == 0 && i + 1 < argc) {
            if ((threads = parse_count(argv[++i])) < 0 || threads > 256) return usage_error("bench: bad --threads '%s'", argv[i]);
        } else if (strcmp(argv[i], "--repeat") == 0 && i + 1 < argc) {
            if ((repeat = parse_count(argv[++i])) < 0) return usage_error("bench: bad --repeat '%s'", argv[i]);
            if (repeat < 5) repeat = 5;
        } else if (strcmp(argv[i], "--sizes") == 0 && i + 1 < argc) {
            char *p = argv[++i], *end;
            n_sizes = 0;
            while (*p && n_sizes < 16) {
                long v = strtol(p, &end, 10);
                if (end == p || v < 1 || v > 16384) return usage_error("bench: bad --sizes '%s'", argv[i]);
                sizes[n_sizes++] = (int)v;
                p = *end == ',' ? end + 1 : end;
                if (*end && *end != ',') return usage_error("bench: bad --sizes '%s'", argv[i]);
            }
        } else return usage_error("bench matmul: unknown option '%s'", argv[i]);
    }
    if (threads > 1) {
        pool = sf_thread_pool_create(threads);
        sf_context_set_thread_pool(&ctx, pool);
    }
    if (!json) printf("%-6s %8s %12s %10s\n", "size", "threads", "median ms", "GFLOP/s");
    cli_progress_start(&progress, "bench matmul", (double)n_sizes * repeat, "runs");
    for (s = 0; s < n_sizes; s++) {
        int n = sizes[s], r;
        size_t nn = (size_t)n * n, q;
        float *a = (float *)malloc(nn * 4), *b = (float *)malloc(nn * 4), *c = (float *)malloc(nn * 4);
        double *times = (double *)malloc(sizeof(double) * (size_t)repeat), med, gflops;
        sf_rng rng;
        if (!a || !b || !c || !times) { fprintf(stderr, "shapeflow: bench: out of memory\n"); return EXIT_FAILED; }
        sf_rng_seed(&rng, (uint64_t)n, 0);
        for (q = 0; q < nn; q++) { a[q] = sf_rng_uniform(&rng) - 0.5f; b[q] = sf_rng_uniform(&rng) - 0.5f; c[q] = 0; }
        if (sf_sgemm(&ctx, 0, 0, n, n, n, 1.0f, a, n, b, n, 0.0f, c, n) != SF_OK) {
            fprintf(stderr, "shapeflow: bench: %s\n", ctx.message);
            return EXIT_FAILED;
        }
        for (r = 0; r < repeat; r++) {
            double t0 = now_seconds();
            sf_sgemm(&ctx, 0, 0, n, n, n, 1.0f, a, n, b, n, 0.0f, c, n);
            times[r] = now_seconds() - t0;
            cli_progress_update(&progress, (double)s * repeat + r + 1, NULL);
        }
        qsort(times, (size_t)repeat, sizeof *times, cmp_double);
        med = repeat % 2 ? times[repeat / 2] : 0.5 * (times[repeat / 2 - 1] + times[repeat / 2]);
        gflops = 2.0 * n * (double)n * n / med * 1e-9;
        if (json) printf("{\"bench\":\"matmul\",\"case\":\"%d\",\"threads\":%d,\"median_ms\":%.4f,\"gflops\":%.2f}\n", n, threads, med * 1e3, gflops);
        else printf("%-6d %8d %12.3f %10.1f\n", n, threads, med * 1e3, gflops);
        fflush(stdout);
        free(a); free(b); free(c); free(times);
    }
    cli_progress_end(&progress, (double)n_sizes * repeat, NULL);
    sf_thread_pool_destroy(pool);
    sf_context_release(&ctx);
    return EXIT_OK;
}

/* ------------------------------------------------------------------------------ main */
static const char *main_help =
    "usage: shapeflow COMMAND [ARGS] [--help]\n"
    "\n"
    "shapeflow " SF_VERSION " - learning on 3D shapes (deformation flows, deformation-guided matching).\n"
    "\n"
    "commands:\n"
    "  info MESH          counts, components, bounding box, area, edges, what cleaning would do\n"
    "  geodesic MESH      geodesic distances from a vertex (Dijkstra over the edges)\n"
    "  patches MESH       the geodesic patch hierarchy (FPS + Voronoi cells), as PLY and JSON\n"
    "  ckpt info|half    list the tensors and metadata of a safetensors file; store its floats as float16\n"
    "  voxelize SHAPE     a mesh or point set as an R^3 voxel grid (surface or solid), binvox\n"
    "  scan MESH          a simulated single-view depth scan (pinhole camera), as a PLY point set\n"
    "  ffd apply|fit      deform a shape by a flow, or fit the flow between two shapes\n"
    "  flow info          the layers, shapes and parameter count of a deformation-flow network, or a model's metadata\n"
    "  flow shape         a procedural shape of the flow dataset as a mesh (any attribute level)\n"
    "  flow train         train a flow (or synthesis) network on a flow dataset, or fine-tune one\n"
    "  flow eval          the paper's Tables 2-4 and robustness curves: models, kNN, identity, fit floor\n"
    "  deform MODEL SHAPE deform a mesh, point set or scan by named intentions (\"comfortable+\")\n"
    "  flow data          generate the flow dataset: procedural shapes, attributes, fitted flows, shards\n"
    "  flow stats DIR     a dataset's step sizes and the errors of the trivial baselines\n"
    "  flow attributes    the semantic attributes and the parameters each one moves\n"
    "  match X Y          dense correspondence by the shipped network (or rigid, wks, zoomout)\n"
    "  match train        train the matching networks on generated pairs (unsupervised)\n"
    "  match export|bench a pair for the PyTorch twin; time a training step\n"
    "  match data|real    matching pairs with exact ground truth: generated bodies, or real meshes bent at a joint\n"
    "  match eval         geodesic, PCK and cycle errors of a correspondence, or of every pair of a directory\n"
    "  match eigs MESH    cotangent-Laplacian eigenvalues (shift-invert Lanczos)\n"
    "  render SHAPE       a picture of a mesh or point set (PNG): shading, colors, panels, grids, flows\n"
    "  plot LOG|TABLE     an SVG chart of a JSON-lines training log or a CSV table\n"
    "  bench matmul       time the library's matrix multiply\n"
    "  bench patches      time the patch hierarchy and the center distances\n"
    "  bench feastconv    time the FeaStConv layer forward and backward\n"
    "  bench conv3d       time the flow networks' convolutions and whole training steps\n"
    "  bench voxel|ffd|scan  time voxelization, FFD and flow fitting, ray casting and scans\n"
    "  bench trainer      the training loop's own cost on an F1-16 step\n"
    "  bench render       time the rasterizer and the PNG writer\n"
    "  bench dataset      the flow dataset's generation, write and read rates\n"
    "  bench deform       sf_flow_deform end to end on a >= 100k-triangle mesh (F2-32 by default)\n"
    "\n"
    "'shapeflow COMMAND --help' explains a command. Exit codes: 0 ok, 1 failed, 2 bad usage.\n";

int main(int argc, char **argv)
{
    if (argc < 2) { fputs(main_help, stderr); return EXIT_USAGE; }
    if (is_help(argv[1])) { fputs(main_help, stdout); return EXIT_OK; }
    if (strcmp(argv[1], "--version") == 0) { printf("shapeflow %s\n", SF_VERSION); return EXIT_OK; }
    if (strcmp(argv[1], "ckpt") == 0) return cmd_ckpt(argc - 1, argv + 1);
    if (strcmp(argv[1], "info") == 0) return cmd_info(argc - 1, argv + 1);
    if (strcmp(argv[1], "geodesic") == 0) return cmd_geodesic(argc - 1, argv + 1);
    if (strcmp(argv[1], "patches") == 0) return cmd_patches(argc - 1, argv + 1);
    if (strcmp(argv[1], "bench") == 0) return cmd_bench(argc - 1, argv + 1);
    if (strcmp(argv[1], "flow") == 0) return cmd_flow(argc - 1, argv + 1);
    if (strcmp(argv[1], "voxelize") == 0) return cmd_voxelize(argc - 1, argv + 1);
    if (strcmp(argv[1], "scan") == 0) return cmd_scan(argc - 1, argv + 1);
    if (strcmp(argv[1], "ffd") == 0) return cmd_ffd(argc - 1, argv + 1);
    if (strcmp(argv[1], "render") == 0) return cmd_render(argc - 1, argv + 1);
    if (strcmp(argv[1], "plot") == 0) return cmd_plot(argc - 1, argv + 1);
    if (strcmp(argv[1], "deform") == 0) return cmd_deform(argc - 1, argv + 1);
    if (strcmp(argv[1], "match") == 0) return cmd_match(argc - 1, argv + 1);
    return usage_error("unknown command '%s'", argv[1]);
}
