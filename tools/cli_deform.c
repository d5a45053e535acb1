/* shapeflow deform: a trained flow model deforms a mesh, a point set or a depth scan by named
   intentions, through sf_flow_deform. */
#define _POSIX_C_SOURCE 200809L
#define SF_THREADS   /* the pool's declarations (its code: the implementation, tools/shapeflow.c or build/obj/shapeflow.o) */
#include "cli.h"
#include <math.h>
#include <stdlib.h>
#include <string.h>

static const char *deform_help =
    "usage: shapeflow deform MODEL INPUT --attr NAME[+|-][,NAME[+|-]...]|all|all- [--steps K] [--every-step]\n"
    "                        [--type mesh|points|scan] -o OUTPUT [--grid GRID.png] [--flow FLOW.safetensors]\n"
    "                        [--png BEFORE_AFTER.png] [--lattice] [--threads T] [--json]\n"
    "\n"
    "Deforms INPUT (a mesh: OBJ, OFF or PLY; a point set: PLY or XYZ; a depth scan: PLY points) with a\n"
    "flow model of its category (shapeflow flow train): the input is voxelized in the model's cube\n"
    "(the category cube [-0.5, 0.5]^3, +y up, +x forward), the network predicts the flow for the\n"
    "intention, and free-form deformation moves every vertex of the full-detail input. NAME+ asks for\n"
    "more of an attribute, NAME- for less (a bare NAME is +); several at once share one intention\n"
    "vector, e.g. --attr sporty+,compact-. K steps feed each output back in (the paper's Fig. 5).\n"
    "--attr all deforms by each attribute in turn (all-: less of each), writing OUTPUT with the\n"
    "attribute's name before the extension (chair.ply: chair-antique.ply, ...).\n"
    "Every file is written atomically (an existing file is replaced whole, never half-written).\n"
    "  --type T     how the network sees the input: mesh (its surface; default when it has faces),\n"
    "               points or scan (its vertices as a point set; default without faces)\n"
    "  --every-step every step's shape, OUTPUT with -1, -2, ... -K before the extension\n"
    "  --grid G     one picture: a row per intention (the input, then each step), labeled\n"
    "  --flow F     the predicted flow of each step: F, then F-2, F-3, ... before the extension\n"
    "  --png P      before, after, and after colored by how far each vertex moved (cube units, viridis)\n"
    "               side by side (--lattice: with the first step's flow as arrows)\n"
    "  --json       one JSON line on stdout per intention: timings, occupancy, warnings, largest displacement\n";

/* path with "-tag" (when given) and "-k" (when k > 0) before its extension */
static void variant_path(const char *path, const char *tag, int k, char *out, size_t cap)
{
    const char *dot = strrchr(path, '.'), *slash = strrchr(path, '/');
    char suffix[96];
    int stem;
    if (!dot || (slash && dot < slash)) dot = path + strlen(path);
    stem = (int)(dot - path);
    snprintf(suffix, sizeof suffix, "%s%s", tag ? "-" : "", tag ? tag : "");
    if (k > 0) snprintf(suffix + strlen(suffix), sizeof suffix - strlen(suffix), "-%d", k);
    snprintf(out, cap, "%.*s%s%s", stem, path, suffix, dot);
}

/* before, after, and after colored by how far each vertex moved (viridis, 0 to the largest
   move): a flow's seams show there as sharp color steps */
static int before_after_png(sf_context *ctx, const sf_flow_model *m, const sf_mesh *before, const sf_mesh *after,
                            int as_points, const sf_flow_field *lattice, const char *path)
{
    const sf_mesh *panels[3];
    sf_render_options ro;
    sf_image img;
    sf_mesh heat;
    float *moved = (float *)malloc(sizeof(float) * (size_t)(after->n_vertices > 0 ? after->n_vertices : 1));
    float top = 0;
    int v, ok = 0;
    memset(&ro, 0, sizeof ro);
    memset(&img, 0, sizeof img);
    memset(&heat, 0, sizeof heat);
    if (!moved) return sf_error(ctx, SF_ERR_NOMEM, "deform: out of memory"), 0;
    if (sf_mesh_copy(ctx, after, &heat) != SF_OK) goto done;
    for (v = 0; v < after->n_vertices; v++) {
        const float *a = before->positions + 3 * (size_t)v, *b = after->positions + 3 * (size_t)v;
        moved[v] = sqrtf((a[0] - b[0]) * (a[0] - b[0]) + (a[1] - b[1]) * (a[1] - b[1]) + (a[2] - b[2]) * (a[2] - b[2]));
        if (moved[v] > top) top = moved[v];
    }
    ro.width = 480; ro.height = 400;
    ro.frame = &m->cube;
    ro.point_cloud = as_points;
    ro.flow = lattice;
    panels[0] = before; panels[1] = after; panels[2] = &heat;
    if (sf_mesh_color_by_values(ctx, &heat, moved, 0.0f, top > 0 ? top : 1.0f) != SF_OK ||
        sf_render_panels(ctx, panels, 3, &ro, &img) != SF_OK) goto done;
    sf_image_colorbar(&img, 3 * 480 - 90, 40, 14, 200, 0.0f, top);
    ok = sf_image_save_png(ctx, path, &img) == SF_OK;
done:
    free(moved);
    sf_mesh_free(&heat);
    sf_image_free(&img);
    return ok;
}

#define GRID_PANEL_W 240
#define GRID_PANEL_H 200

int cmd_deform(int argc, char **argv)
{
    sf_context ctx = {SF_OK, {0}, NULL, NULL, NULL, 0, NULL, NULL, 0, 0};
    const char *model_path = NULL, *input_path = NULL, *attr = NULL, *out = NULL, *flow_path = NULL, *png = NULL, *type_s = NULL, *grid = NULL;
    int steps = 1, threads = 2, json = 0, lattice = 0, every_step = 0, i, rc = EXIT_FAILED, k, n_intent = 1, row;
    sf_thread_pool *pool = NULL;
    sf_flow_model m;
    sf_mesh input, mesh, shots[SF_FLOW_MAX_STEPS + 1];
    sf_flow_deform_options o;
    sf_flow_deform_report rep;
    sf_flow_field flows[SF_FLOW_MAX_STEPS];
    sf_image rows[SF_FLOW_ATTRIBUTES], picture;
    sf_cube frame;
    float intentions[SF_FLOW_ATTRIBUTES][SF_FLOW_ATTRIBUTES];
    char names[SF_FLOW_ATTRIBUTES][48];
    double t0, t_load, t_deform;
    memset(&m, 0, sizeof m);
    memset(&input, 0, sizeof input);
    memset(&mesh, 0, sizeof mesh);
    memset(shots, 0, sizeof shots);
    memset(flows, 0, sizeof flows);
    memset(rows, 0, sizeof rows);
    memset(&picture, 0, sizeof picture);
    memset(&o, 0, sizeof o);
    for (i = 1; i < argc; i++) {
        const char *a = argv[i];
        int more = i + 1 < argc;
        if (is_help(a)) { fputs(deform_help, stdout); return EXIT_OK; }
        else if (strcmp(a, "--attr") == 0 && more) attr = argv[++i];
        else if (strcmp(a, "--steps") == 0 && more) { if ((steps = parse_count(argv[++i])) < 0 || steps > SF_FLOW_MAX_STEPS) return usage_error("deform: --steps '%s' (1 to 64)", argv[i]); }
        else if (strcmp(a, "--type") == 0 && more) type_s = argv[++i];
        else if (strcmp(a, "--flow") == 0 && more) flow_path = argv[++i];
        else if (strcmp(a, "--png") == 0 && more) png = argv[++i];
        else if (strcmp(a, "--grid") == 0 && more) grid = argv[++i];
        else if (strcmp(a, "--every-step") == 0) every_step = 1;
        else if (strcmp(a, "--lattice") == 0) lattice = 1;
        else if (strcmp(a, "--json") == 0) json = 1;
        else if (strcmp(a, "--threads") == 0 && more) { if ((threads = parse_count(argv[++i])) < 0 || threads > 256) return usage_error("deform: bad --threads '%s'", argv[i]); }
        else if (strcmp(a, "-o") == 0 && more) out = argv[++i];
        else if (a[0] == '-') return usage_error("deform: unknown option '%s'", a);
        else if (!model_path) model_path = a;
        else if (!input_path) input_path = a;
        else return usage_error("deform: one MODEL and one INPUT ('%s')", a);
    }
    if (!model_path || !input_path || !attr || !out) { fputs(deform_help, stderr); return EXIT_USAGE; }
    if (steps == 0) return usage_error("deform: --steps '%s' (1 to 64)", "0");
    if (type_s && strcmp(type_s, "mesh") && strcmp(type_s, "points") && strcmp(type_s, "scan"))
        return usage_error("deform: --type '%s' (mesh, points or scan)", type_s);
    if (grid && (steps + 1) * GRID_PANEL_W > SF_IMAGE_MAX_SIDE) return usage_error("deform: --grid with --steps '%s': at most 67 steps a row", "K");
    if (threads > 1) { pool = sf_thread_pool_create(threads); sf_context_set_thread_pool(&ctx, pool); }
    t0 = now_seconds();
    if (sf_flow_model_load(&ctx, model_path, 0, &m) != SF_OK) { fprintf(stderr, "shapeflow: %s\n", ctx.message); goto done; }
    if (strcmp(attr, "all") == 0 || strcmp(attr, "all+") == 0 || strcmp(attr, "all-") == 0) {
        n_intent = SF_FLOW_ATTRIBUTES;
        for (k = 0; k < n_intent; k++) {
            char spec[256];
            snprintf(names[k], sizeof names[k], "%s", sf_shape_attribute_name(m.category, k));
            snprintf(spec, sizeof spec, "%s%s", names[k], attr[3] == '-' ? "-" : "+");
            if (sf_flow_intention_parse(&ctx, m.category, spec, intentions[k]) != SF_OK) { rc = fail_ctx(&ctx); goto done; }
        }
    } else if (sf_flow_intention_parse(&ctx, m.category, attr, intentions[0]) != SF_OK) {
        fprintf(stderr, "shapeflow: deform: %s (%s is a %s model)\n", ctx.message, model_path, sf_shape_category_name(m.category));
        rc = EXIT_USAGE;
        goto done;
    }
    if (m.net.out_channels != 3) { fprintf(stderr, "shapeflow: deform: %s is a synthesis network (%s): it predicts occupancy, not a flow\n", model_path, sf_flow_arch_name(m.net.arch)); goto done; }
    if (sf_mesh_load(&ctx, input_path, NULL, &input, NULL) != SF_OK) { fprintf(stderr, "shapeflow: %s\n", ctx.message); goto done; }
    if (type_s && strcmp(type_s, "mesh") == 0 && input.n_faces == 0) { fprintf(stderr, "shapeflow: deform: %s has no faces: use --type points\n", input_path); goto done; }
    o.as_points = type_s ? strcmp(type_s, "mesh") != 0 : input.n_faces == 0;
    /* the grid frames the input with room to grow, the same for every panel, so that the steps compare */
    if (grid && sf_shape_cube(&ctx, input.positions, input.n_vertices, 0.08f, &frame) != SF_OK) { rc = fail_ctx(&ctx); goto done; }
    t_load = now_seconds() - t0;
    for (row = 0; row < n_intent; row++) {
        const char *tag = n_intent > 1 ? names[row] : NULL;
        char path[1200];
        double largest = 0;
        memcpy(o.intention, intentions[row], sizeof o.intention);
        /* one step at a time (the same as o.steps = K, which feeds each output back in), so that
           every step's shape is at hand for --every-step and the grid */
        sf_mesh_free(&mesh);
        sf_mesh_free(&shots[0]);
        if (sf_mesh_copy(&ctx, &input, &mesh) != SF_OK || sf_mesh_copy(&ctx, &input, &shots[0]) != SF_OK) { rc = fail_ctx(&ctx); goto done; }
        o.steps = 1;
        t_deform = 0;
        for (k = 0; k < steps; k++) {
            o.flows = &flows[k];
            t0 = now_seconds();
            if (sf_flow_deform(&ctx, &m, &mesh, &o, &rep) != SF_OK) { fprintf(stderr, "shapeflow: deform: %s\n", ctx.message); goto done; }
            t_deform += now_seconds() - t0;
            if (rep.max_displacement > largest) largest = rep.max_displacement;
            if (k == 0 && (rep.warnings & SF_FLOW_WARN_EMPTY))
                fprintf(stderr, "shapeflow: deform: warning: the input occupies no voxel of the %s cube [%g, %g]^3: is it in the category's frame (+y up, +x forward, centered, about unit size)?\n",
                        sf_shape_category_name(m.category), (double)m.cube.lo[0], (double)m.cube.hi[0]);
            if (k == 0 && (rep.warnings & SF_FLOW_WARN_FULL))
                fprintf(stderr, "shapeflow: deform: warning: the input fills %.0f%% of the cube: far from any training shape, the flow means little\n", 100.0 * rep.occupancy);
            if (k == 0 && (rep.warnings & SF_FLOW_WARN_OUTSIDE))
                fprintf(stderr, "shapeflow: deform: warning: %d of %d points lie outside the cube [%g, %g]^3: the network does not see them and they do not move\n",
                        rep.n_outside, mesh.n_vertices, (double)m.cube.lo[0], (double)m.cube.hi[0]);
            if (every_step) {
                variant_path(out, tag, k + 1, path, sizeof path);
                if (sf_mesh_save(&ctx, path, &mesh, NULL) != SF_OK) { rc = fail_ctx(&ctx); goto done; }
            }
            if (grid || k + 1 == steps) {
                sf_mesh_free(&shots[k + 1]);
                if (sf_mesh_copy(&ctx, &mesh, &shots[k + 1]) != SF_OK) { rc = fail_ctx(&ctx); goto done; }
            }
        }
        variant_path(out, tag, 0, path, sizeof path);
        if (!every_step && sf_mesh_save(&ctx, path, &mesh, NULL) != SF_OK) { rc = fail_ctx(&ctx); goto done; }
        if (flow_path)
            for (k = 0; k < steps; k++) {
                char p[1200];
                variant_path(flow_path, tag, k > 0 ? k + 1 : 0, p, sizeof p);
                if (sf_flow_field_save(&ctx, p, &flows[k]) != SF_OK) { rc = fail_ctx(&ctx); goto done; }
            }
        if (png) {
            char p[1200];
            variant_path(png, tag, 0, p, sizeof p);
            if (!before_after_png(&ctx, &m, &input, &mesh, o.as_points, lattice ? &flows[0] : NULL, p)) { rc = fail_ctx(&ctx); goto done; }
        }
        if (grid) {
            const sf_mesh *pp[SF_FLOW_MAX_STEPS + 1];
            sf_render_options ro;
            static const unsigned char ink[3] = {40, 40, 40};
            memset(&ro, 0, sizeof ro);
            ro.width = GRID_PANEL_W; ro.height = GRID_PANEL_H;
            ro.frame = &frame;
            ro.point_cloud = o.as_points;
            for (k = 0; k <= steps; k++) pp[k] = &shots[k];
            if (sf_render_panels(&ctx, pp, steps + 1, &ro, &rows[row]) != SF_OK) { rc = fail_ctx(&ctx); goto done; }
            for (k = 0; k <= steps; k++) {
                char label[320];
                if (k == 0) snprintf(label, sizeof label, "input");
                else snprintf(label, sizeof label, "%s%s %d", n_intent > 1 ? names[row] : attr, n_intent > 1 ? (attr[3] == '-' ? "-" : "+") : "", k);
                sf_image_text(&rows[row], GRID_PANEL_W * k + 5, 5, 2, label, ink);
            }
        }
        if (json)
            printf("{\"model\":\"%s\",\"category\":\"%s\",\"intention\":\"%s\",\"output\":\"%s\",\"vertices\":%d,\"faces\":%d,\"steps\":%d,\"load_s\":%.4f,\"deform_s\":%.4f,"
                   "\"voxelize_s\":%.4f,\"network_s\":%.4f,\"ffd_s\":%.4f,\"occupancy\":%.4f,\"outside\":%d,\"warnings\":%d,\"max_displacement\":%.5f}\n",
                   sf_flow_arch_name(m.net.arch), sf_shape_category_name(m.category), tag ? tag : attr, path, mesh.n_vertices, mesh.n_faces, steps, t_load, t_deform,
                   rep.seconds_voxelize, rep.seconds_network, rep.seconds_ffd, rep.occupancy, rep.n_outside, rep.warnings, largest);
        else
            fprintf(stderr, "deform: %s -> %s: %d steps of %s%s, largest move %.4f (cube units); %.1f ms (last step: voxelize %.1f, network %.1f, FFD %.1f), model load %.0f ms\n",
                    input_path, every_step ? "every step" : path, steps, tag ? tag : attr, tag ? (attr[3] == '-' ? "-" : "+") : "", largest, 1e3 * t_deform,
                    1e3 * rep.seconds_voxelize, 1e3 * rep.seconds_network, 1e3 * rep.seconds_ffd, 1e3 * t_load);
    }
    if (grid) {
        if (!cli_stack_images(&ctx, rows, n_intent, &picture) || sf_image_save_png(&ctx, grid, &picture) != SF_OK) { rc = fail_ctx(&ctx); goto done; }
        fprintf(stderr, "deform: %s: %d row%s of the input and %d step%s\n", grid, n_intent, n_intent > 1 ? "s" : "", steps, steps > 1 ? "s" : "");
    }
    rc = EXIT_OK;
done:
    for (k = 0; k < SF_FLOW_MAX_STEPS; k++) sf_flow_field_free(&flows[k]);
    for (k = 0; k <= SF_FLOW_MAX_STEPS; k++) sf_mesh_free(&shots[k]);
    for (k = 0; k < SF_FLOW_ATTRIBUTES; k++) sf_image_free(&rows[k]);
    sf_image_free(&picture);
    sf_mesh_free(&input);
    sf_mesh_free(&mesh);
    sf_flow_model_free(&m);
    sf_context_release(&ctx);
    if (pool) sf_thread_pool_destroy(pool);
    return rc;
}

static const char *flow_shape_help =
    "usage: shapeflow flow shape --category C [--id N] [--seed S] [--split] [--attr NAME --level L] [--subdivide K]\n"
    "                            [--points N] -o OUT.obj|.ply|.off|.xyz\n"
    "\n"
    "A procedural shape of the flow dataset as a mesh: shape N of category C with dataset seed S (the\n"
    "same shape flow data makes), optionally at level L (0..5) of one attribute. --split prints which\n"
    "split (train, val, test of a 400-shape dataset: pass --shapes N for another size) it belongs to.\n"
    "--subdivide K splits every triangle into 4, K times (a chair's 7k triangles become 113k at K = 2).\n"
    "--points N writes N uniform surface samples instead, a point set as the dataset's (2,048 there).\n";

int cmd_flow_shape(int argc, char **argv)
{
    sf_context ctx = {SF_OK, {0}, NULL, NULL, NULL, 0, NULL, NULL, 0, 0};
    const char *cat_s = NULL, *out = NULL, *attr = NULL;
    int id = 0, i, category, a = -1, split = 0, shapes = 400, subdiv = 0, k, n_points = 0;
    double level = -1;
    unsigned long long seed = 1;
    sf_shape_params p, q;
    sf_mesh mesh;
    memset(&mesh, 0, sizeof mesh);
    for (i = 2; i < argc; i++) {
        const char *s = argv[i];
        int more = i + 1 < argc;
        if (is_help(s)) { fputs(flow_shape_help, stdout); return EXIT_OK; }
        else if (strcmp(s, "--category") == 0 && more) cat_s = argv[++i];
        else if (strcmp(s, "--id") == 0 && more) { char *e; long v = strtol(argv[++i], &e, 10); if (*e || v < 0 || v > 1 << 20) return usage_error("flow shape: bad --id '%s'", argv[i]); id = (int)v; }
        else if (strcmp(s, "--shapes") == 0 && more) { if ((shapes = parse_count(argv[++i])) < 0) return usage_error("flow shape: bad --shapes '%s'", argv[i]); }
        else if (strcmp(s, "--seed") == 0 && more) { char *e; seed = strtoull(argv[++i], &e, 10); if (*e) return usage_error("flow shape: bad --seed '%s'", argv[i]); }
        else if (strcmp(s, "--attr") == 0 && more) attr = argv[++i];
        else if (strcmp(s, "--level") == 0 && more) { char *e; level = strtod(argv[++i], &e); if (*e || !(level >= 0 && level <= 5)) return usage_error("flow shape: --level '%s' (0 to 5)", argv[i]); }
        else if (strcmp(s, "--split") == 0) split = 1;
        else if (strcmp(s, "--points") == 0 && more) { if ((n_points = parse_count(argv[++i])) <= 0) return usage_error("flow shape: --points '%s' (1 to 2^20)", argv[i]); }
        else if (strcmp(s, "--subdivide") == 0 && more) { subdiv = atoi(argv[++i]); if (subdiv < 0 || subdiv > 4) return usage_error("flow shape: --subdivide '%s' (0 to 4)", argv[i]); }
        else if (strcmp(s, "-o") == 0 && more) out = argv[++i];
        else return usage_error("flow shape: unknown option '%s'", s);
    }
    if (!cat_s || !out) { fputs(flow_shape_help, stderr); return EXIT_USAGE; }
    if ((category = sf_shape_category_from_name(cat_s)) < 0) return usage_error("flow shape: unknown --category '%s' (car, shoe, chair, airplane)", cat_s);
    if (attr && (a = sf_shape_attribute_from_name(category, attr)) < 0) {
        char list[256];
        int k;
        list[0] = 0;
        for (k = 0; k < SF_FLOW_ATTRIBUTES; k++) { strcat(list, k ? ", " : ""); strcat(list, sf_shape_attribute_name(category, k)); }
        fprintf(stderr, "shapeflow: flow shape: '%s' is not a %s attribute (%s)\n", attr, cat_s, list);
        return EXIT_USAGE;
    }
    if ((a >= 0) != (level >= 0)) return usage_error("flow shape: --attr and --level go together%s", "");
    if (sf_flow_base_shape(&ctx, seed, category, id, &p) != SF_OK) { fprintf(stderr, "shapeflow: %s\n", ctx.message); return EXIT_FAILED; }
    q = p;
    if (a >= 0 && sf_shape_at_level(&ctx, &p, a, (float)level, &q) != SF_OK) { fprintf(stderr, "shapeflow: %s\n", ctx.message); return EXIT_FAILED; }
    if (sf_shape_build(&ctx, &q, &mesh, NULL) != SF_OK) { fprintf(stderr, "shapeflow: %s\n", ctx.message); sf_mesh_free(&mesh); return EXIT_FAILED; }
    for (k = 0; k < subdiv; k++)
        if (sf_mesh_subdivide(&ctx, &mesh) != SF_OK) { fprintf(stderr, "shapeflow: %s\n", ctx.message); sf_mesh_free(&mesh); return EXIT_FAILED; }
    if (n_points > 0) {
        /* a point set as the dataset's: uniform surface samples (seeded by the shape) */
        sf_surface_sample *smp = (sf_surface_sample *)malloc(sizeof *smp * (size_t)n_points);
        sf_mesh pts;
        sf_rng rng;
        memset(&pts, 0, sizeof pts);
        sf_rng_seed(&rng, seed, 0x9e3779b97f4a7c15ull ^ (unsigned long long)id);
        if (!smp || sf_mesh_sample_surface(&ctx, &mesh, n_points, &rng, smp) != SF_OK || sf_mesh_alloc(&ctx, &pts, n_points, 0, 0, 0) != SF_OK) {
            fprintf(stderr, "shapeflow: %s\n", smp ? ctx.message : "out of memory"); free(smp); sf_mesh_free(&pts); sf_mesh_free(&mesh); return EXIT_FAILED;
        }
        for (k = 0; k < n_points; k++) memcpy(pts.positions + 3 * (size_t)k, smp[k].point, sizeof smp[k].point);
        free(smp);
        sf_mesh_free(&mesh);
        mesh = pts;
    }
    if (sf_mesh_save(&ctx, out, &mesh, NULL) != SF_OK) { fprintf(stderr, "shapeflow: %s\n", ctx.message); sf_mesh_free(&mesh); return EXIT_FAILED; }
    if (split) printf("%s\n", id < shapes ? sf_flow_split_name(sf_flow_split_of(seed, category, shapes, id)) : "none");
    sf_mesh_free(&mesh);
    sf_context_release(&ctx);
    return EXIT_OK;
}

/* bench deform: sf_flow_deform end to end (voxelize, network, FFD) on a mesh of >= 100k triangles:
   the first call on a fresh model (its scratch not yet planned), then, after
   sf_flow_model_prepare, the median of --repeat calls. */
static int cmp_double(const void *a, const void *b)
{
    double x = *(const double *)a, y = *(const double *)b;
    return x < y ? -1 : x > y;
}

int bench_deform(int argc, char **argv)
{
    sf_context ctx = {SF_OK, {0}, NULL, NULL, NULL, 0, NULL, NULL, 0, 0};
    const char *model_path = NULL, *arch_s = "F2-32", *mesh_path = NULL;
    int threads = 2, repeat = 9, json = 0, i, arch, k;
    sf_thread_pool *pool = NULL;
    sf_flow_model m;
    sf_mesh base, work;
    sf_flow_deform_options o;
    sf_flow_deform_report rep;
    double t0, cold, warm[64], med, load_s;
    memset(&base, 0, sizeof base);
    memset(&work, 0, sizeof work);
    for (i = 2; i < argc; i++) {
        const char *a = argv[i];
        int more = i + 1 < argc;
        if (is_help(a)) {
            fputs("usage: shapeflow bench deform [--model MODEL | --arch F2-32] [--mesh FILE] [--threads T] [--repeat N] [--json]\n"
                  "sf_flow_deform end to end on a >= 100k-triangle chair (shape 3 of seed 1 subdivided twice) or FILE\n"
                  "(subdivided to >= 100k): the first call on a fresh model, and after sf_flow_model_prepare the\n"
                  "median of N calls. Without --model the network has He weights (the time does not depend on them).\n", stdout);
            return EXIT_OK;
        }
        else if (strcmp(a, "--model") == 0 && more) model_path = argv[++i];
        else if (strcmp(a, "--arch") == 0 && more) arch_s = argv[++i];
        else if (strcmp(a, "--mesh") == 0 && more) mesh_path = argv[++i];
        else if (strcmp(a, "--threads") == 0 && more) { if ((threads = parse_count(argv[++i])) < 0 || threads > 256) return usage_error("bench deform: bad --threads '%s'", argv[i]); }
        else if (strcmp(a, "--repeat") == 0 && more) { if ((repeat = parse_count(argv[++i])) < 0 || repeat > 64) return usage_error("bench deform: bad --repeat '%s'", argv[i]); }
        else if (strcmp(a, "--json") == 0) json = 1;
        else return usage_error("bench deform: unknown option '%s'", a);
    }
    if (threads > 1) { pool = sf_thread_pool_create(threads); sf_context_set_thread_pool(&ctx, pool); }
    t0 = now_seconds();
    if (model_path) { if (sf_flow_model_load(&ctx, model_path, 0, &m) != SF_OK) return fail_ctx(&ctx); }
    else {
        sf_flownet_options no;
        if ((arch = sf_flow_arch_from_name(arch_s)) < 0) return usage_error("bench deform: unknown --arch '%s'", arch_s);
        memset(&no, 0, sizeof no);
        no.he_init = 1;
        if (sf_flow_model_init(&ctx, &m, (sf_flow_arch)arch, SF_SHAPE_CHAIR, SF_FFD_BSPLINE, &no) != SF_OK) return fail_ctx(&ctx);
    }
    load_s = now_seconds() - t0;
    if (m.net.out_channels != 3) return usage_error("bench deform: %s predicts occupancy, not a flow", sf_flow_arch_name(m.net.arch));
    if (mesh_path) { if (sf_mesh_load(&ctx, mesh_path, NULL, &base, NULL) != SF_OK) return fail_ctx(&ctx); }
    else {
        sf_shape_params p;
        if (sf_flow_base_shape(&ctx, 1, m.category, 3, &p) != SF_OK || sf_shape_build(&ctx, &p, &base, NULL) != SF_OK) return fail_ctx(&ctx);
    }
    while (base.n_faces < 100000) if (sf_mesh_subdivide(&ctx, &base) != SF_OK) return fail_ctx(&ctx);
    memset(&o, 0, sizeof o);
    if (sf_flow_intention_parse(&ctx, m.category, sf_shape_attribute_name(m.category, 0), o.intention) != SF_OK) return fail_ctx(&ctx);
    if (sf_mesh_copy(&ctx, &base, &work) != SF_OK) return fail_ctx(&ctx);
    t0 = now_seconds();
    if (sf_flow_deform(&ctx, &m, &work, &o, &rep) != SF_OK) return fail_ctx(&ctx);
    cold = now_seconds() - t0;
    if (sf_flow_model_prepare(&ctx, &m, 1) != SF_OK) return fail_ctx(&ctx);
    for (k = 0; k < repeat; k++) {
        memcpy(work.positions, base.positions, sizeof(float) * 3 * (size_t)base.n_vertices);
        t0 = now_seconds();
        if (sf_flow_deform(&ctx, &m, &work, &o, &rep) != SF_OK) return fail_ctx(&ctx);
        warm[k] = now_seconds() - t0;
    }
    qsort(warm, (size_t)repeat, sizeof(double), cmp_double);
    med = warm[repeat / 2];
    if (json)
        printf("{\"case\":\"deform\",\"arch\":\"%s\",\"faces\":%d,\"vertices\":%d,\"threads\":%d,\"load_ms\":%.2f,\"first_ms\":%.2f,"
               "\"median_ms\":%.2f,\"min_ms\":%.2f,\"max_ms\":%.2f,\"voxelize_ms\":%.2f,\"network_ms\":%.2f,\"ffd_ms\":%.2f}\n",
               sf_flow_arch_name(m.net.arch), base.n_faces, base.n_vertices, threads, 1e3 * load_s, 1e3 * cold, 1e3 * med, 1e3 * warm[0],
               1e3 * warm[repeat - 1], 1e3 * rep.seconds_voxelize, 1e3 * rep.seconds_network, 1e3 * rep.seconds_ffd);
    else
        printf("deform %s, %d triangles, %d threads: first call %.1f ms, then median %.1f ms (min %.1f, max %.1f) of %d; last call: voxelize %.1f, network %.1f, FFD %.1f ms\n",
               sf_flow_arch_name(m.net.arch), base.n_faces, threads, 1e3 * cold, 1e3 * med, 1e3 * warm[0], 1e3 * warm[repeat - 1], repeat,
               1e3 * rep.seconds_voxelize, 1e3 * rep.seconds_network, 1e3 * rep.seconds_ffd);
    sf_mesh_free(&base); sf_mesh_free(&work);
    sf_flow_model_free(&m);
    sf_context_release(&ctx);
    if (pool) sf_thread_pool_destroy(pool);
    return EXIT_OK;
}
