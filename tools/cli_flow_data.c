/* shapeflow flow data | flow stats | flow attributes, and bench dataset: the flow system's data. */
#define _POSIX_C_SOURCE 200809L
#define SF_THREADS   /* the pool's declarations (its code: the implementation, tools/shapeflow.c or build/obj/shapeflow.o) */
#include "cli.h"
#include <errno.h>
#include <math.h>
#include <stdlib.h>
#include <string.h>
#include <sys/stat.h>
#include <sys/types.h>
#include <unistd.h>

static const char *flow_data_help =
    "usage: shapeflow flow data [--category car|shoe|chair|airplane|all] [--res 16|32|64] [--shapes N]\n"
    "                           [--types mesh,points,scan] [--augment K] [--train-points N] [--seed S] [--basis bspline|bernstein]\n"
    "                           [--per-shard K] [--threads T] [--preview] [--preview-only] -o DIR\n"
    "\n"
    "Generates the deformation-flow dataset of the procedural categories: for each of N shapes a\n"
    "category (split by shape: 20% test, 10% of the rest validation), 5 attributes x 5 steps x 2\n"
    "directions of (voxelized input, intention, fitted target flow) for each input type, with K\n"
    "augmented copies of every training and validation sample (part removal, quarter turns and\n"
    "whole-voxel shifts, point jitter). Written as safetensors shards DIR/CATEGORY/SPLIT-NNNN.safetensors\n"
    "(K shapes each, atomically) and DIR/dataset.json. Rerunning skips the shards that are finished,\n"
    "and refuses a DIR made with other options. Ctrl-C stops after the shard in hand.\n"
    "  --shapes N     shapes a category (default 400)       --res R       lattice and grid (default 32)\n"
    "  --augment K    augmented copies (default 7)          --per-shard K shapes a shard (default 4)\n"
    "  --train-points N  evaluation points of a training sample (default 256): kNN's entries are made\n"
    "                 of them, and flow train --point-loss learns from them\n"
    "  --preview      also DIR/preview-CATEGORY.png (16 random shapes), DIR/attributes-CATEGORY.png\n"
    "                 (one shape at levels 0..5 of each attribute) and DIR/pairs-CATEGORY.png (for each\n"
    "                 attribute the step 2 -> 3: the source, the source deformed by the stored target\n"
    "                 flow, the true target; the label gives the mean vertex error, cube edges x 10^-2);\n"
    "                 --preview-only: only those\n";

static const char *flow_stats_help =
    "usage: shapeflow flow stats DIR [--category NAME|all] [--type mesh|points|scan] [--json]\n"
    "\n"
    "What a network has to beat, per category and attribute, on the test shards (errors are mean\n"
    "distances of the evaluation points to their true deformed places, in cube edges x 10^-2):\n"
    "  step       the mean displacement of a step (identity: no flow at all)\n"
    "  affine     the best affine map of each test pair, fitted to that very pair (an oracle)\n"
    "  meanflow   the mean of the training flows of the same attribute and direction\n"
    "  floor      the fitted target flow itself (its residual: the floor no network can beat)\n"
    "and the fraction of deformed points that leave the cube. --type: only that input type's samples\n"
    "(the default averages the three).\n";

static const char *flow_attributes_help =
    "usage: shapeflow flow attributes [--category NAME|all] [--markdown]\n"
    "\n"
    "The semantic attributes of each category and the parameters each one moves over its whole\n"
    "range (level 0 to level 5), in the parameter's units (cube edges, ratios or exponents).\n";


static int parse_category_arg(const char *s, int *first, int *last)
{
    int c;
    if (strcmp(s, "all") == 0) { *first = 0; *last = SF_SHAPE_CATEGORY_COUNT - 1; return 1; }
    c = sf_shape_category_from_name(s);
    if (c < 0) return 0;
    *first = *last = c;
    return 1;
}


static int make_dir(const char *path)
{
    if (mkdir(path, 0777) == 0 || errno == EEXIST) return 1;
    fprintf(stderr, "shapeflow: cannot create directory %s: %s\n", path, strerror(errno));
    return 0;
}

/* --- pictures of the generator --------------------------------------------------------------- */
/* rows of `cols` pictures, each row framed by the union of its shapes' bounds; labels (one a row,
   or NULL) written at the top left of each row */
static int save_grid(sf_context *ctx, const char *path, sf_mesh *meshes, int n, int cols, int w, int h, const sf_cube *frame,
                     const char *const *labels)
{
    static const unsigned char ink[3] = {40, 40, 40};
    const sf_mesh *ptr[64];
    sf_render_options ro;
    sf_image img, row;
    int r, rows = (n + cols - 1) / cols, y, i;
    memset(&ro, 0, sizeof ro);
    memset(&img, 0, sizeof img);
    ro.width = w; ro.height = h; ro.frame = frame;
    for (i = 0; i < n && i < 64; i++) ptr[i] = &meshes[i];
    if (sf_image_alloc(ctx, &img, w * cols, h * rows, 3) != SF_OK) return 0;
    memset(img.pixels, 255, (size_t)img.width * img.height * 3);
    for (r = 0; r < rows; r++) {
        int k = n - r * cols < cols ? n - r * cols : cols;
        memset(&row, 0, sizeof row);
        if (sf_render_panels(ctx, ptr + r * cols, k, &ro, &row) != SF_OK) { sf_image_free(&img); return 0; }
        for (y = 0; y < h; y++) memcpy(img.pixels + ((size_t)(r * h + y) * img.width) * 3, row.pixels + (size_t)y * row.width * 3, (size_t)row.width * 3);
        sf_image_free(&row);
        if (labels && labels[r]) sf_image_text(&img, 8, r * h + 8, 2, labels[r], ink);
    }
    r = sf_image_save_png(ctx, path, &img) == SF_OK;
    sf_image_free(&img);
    return r;
}

static int write_previews(sf_context *ctx, const char *dir, int category, uint64_t seed, int n_shapes)
{
    sf_mesh meshes[30];
    char path[1024];
    sf_shape_params base, lv;
    int i, a, l, ok = 1, n = n_shapes < 16 ? n_shapes : 16;
    memset(meshes, 0, sizeof meshes);
    for (i = 0; i < n && ok; i++)
        ok = sf_flow_base_shape(ctx, seed, category, i, &base) == SF_OK && sf_shape_build(ctx, &base, &meshes[i], NULL) == SF_OK;
    snprintf(path, sizeof path, "%s/preview-%s.png", dir, sf_shape_category_name(category));
    if (ok) ok = save_grid(ctx, path, meshes, n, 4, 320, 240, NULL, NULL);
    if (ok) printf("%s\n", path);
    for (i = 0; i < 30; i++) sf_mesh_free(&meshes[i]);
    /* one shape, each attribute a row, levels 0..5 along it (each row framed alike) */
    if (ok) ok = sf_flow_base_shape(ctx, seed, category, 0, &base) == SF_OK;
    for (a = 0; a < SF_FLOW_ATTRIBUTES && ok; a++)
        for (l = 0; l < SF_FLOW_LEVELS && ok; l++)
            ok = sf_shape_at_level(ctx, &base, a, (float)l, &lv) == SF_OK && sf_shape_build(ctx, &lv, &meshes[a * SF_FLOW_LEVELS + l], NULL) == SF_OK;
    snprintf(path, sizeof path, "%s/attributes-%s.png", dir, sf_shape_category_name(category));
    if (ok) {
        const char *labels[SF_FLOW_ATTRIBUTES];
        for (a = 0; a < SF_FLOW_ATTRIBUTES; a++) labels[a] = sf_shape_attribute_name(category, a);
        ok = save_grid(ctx, path, meshes, 30, SF_FLOW_LEVELS, 220, 170, NULL, labels);
    }
    if (ok) printf("%s\n", path);
    for (i = 0; i < 30; i++) sf_mesh_free(&meshes[i]);
    if (!ok) fprintf(stderr, "shapeflow: flow data: preview: %s\n", ctx->message);
    return ok;
}

/* a growable memory buffer for the shard written to memory */
typedef struct mem_buf { unsigned char *p; size_t len, cap; } mem_buf;
static int mem_write(void *user, const void *data, size_t size)
{
    mem_buf *b = (mem_buf *)user;
    if (b->len + size > b->cap) {
        size_t c = b->cap ? b->cap : 1 << 20;
        unsigned char *q;
        while (c < b->len + size) c *= 2;
        if (!(q = (unsigned char *)realloc(b->p, c))) return 1;
        b->p = q; b->cap = c;
    }
    memcpy(b->p + b->len, data, size);
    b->len += size;
    return 0;
}

/* The stored targets at work: shape 0 of the dataset's options, for each attribute the pair
   from level 2 to 3 ("more"), read back from a shard made in memory: the source mesh, the source
   deformed by the stored flow, and the true target, with the mean vertex error in the label. */
static int write_pair_preview(sf_context *ctx, const char *dir, int category, const sf_flow_data_options *opts)
{
    sf_flow_data_options o = *opts;
    sf_flow_samples s;
    sf_flow_shard sh;
    mem_buf buf = {NULL, 0, 0};
    sf_mesh meshes[3 * SF_FLOW_ATTRIBUTES];
    char labels_text[SF_FLOW_ATTRIBUTES][64], path[1024];
    const char *labels[SF_FLOW_ATTRIBUTES];
    sf_shape_params base, lv;
    float *flow = NULL;
    int a, i, ok;
    size_t nv;
    memset(&s, 0, sizeof s);
    memset(meshes, 0, sizeof meshes);
    o.types = 1 << SF_FLOW_DATA_MESH;
    o.augment = 0;
    nv = (size_t)o.res * o.res * o.res;
    ok = sf_flow_samples_add_shape(ctx, &s, &o, category, 0) == SF_OK &&
         sf_flow_samples_write_to_func(ctx, &s, o.basis, mem_write, &buf) == SF_OK &&
         sf_flow_shard_load_memory(ctx, buf.p, buf.len, "preview", &sh) == SF_OK;
    sf_flow_samples_free(&s);
    if (ok) ok = (flow = (float *)malloc(3 * nv * sizeof(float))) != NULL && sf_flow_base_shape(ctx, o.seed, category, 0, &base) == SF_OK;
    for (a = 0; a < SF_FLOW_ATTRIBUTES && ok; a++) {
        sf_flow_field f;
        double err = 0;
        int v;
        for (i = 0; i < sh.n; i++) {
            const int32_t *inf = sh.info + 7 * (size_t)i;
            if (inf[2] == a && inf[3] == 2 && inf[4] == 1) break;
        }
        ok = i < sh.n && sf_flow_shard_sample(ctx, &sh, i, NULL, NULL, flow) == SF_OK;
        for (v = 0; v < 2 && ok; v++)
            ok = sf_shape_at_level(ctx, &base, a, 2.0f + (float)v, &lv) == SF_OK && sf_shape_build(ctx, &lv, &meshes[3 * a + 2 * v], NULL) == SF_OK;
        ok = ok && sf_shape_at_level(ctx, &base, a, 2.0f, &lv) == SF_OK && sf_shape_build(ctx, &lv, &meshes[3 * a + 1], NULL) == SF_OK;
        if (!ok) break;
        memset(&f, 0, sizeof f);
        ok = sf_flow_field_alloc(ctx, &f, sh.res, &sh.cube, sh.basis) == SF_OK;
        if (!ok) break;
        sf_flow_field_from_channels(&f, flow);
        ok = sf_ffd_apply_mesh(ctx, &f, &meshes[3 * a + 1]) == SF_OK;
        sf_flow_field_free(&f);
        for (v = 0; v < meshes[3 * a + 1].n_vertices && ok; v++) {
            const float *p = meshes[3 * a + 1].positions + 3 * v, *q = meshes[3 * a + 2].positions + 3 * v;
            err += sqrt((double)(p[0] - q[0]) * (p[0] - q[0]) + (double)(p[1] - q[1]) * (p[1] - q[1]) + (double)(p[2] - q[2]) * (p[2] - q[2]));
        }
        if (ok) err /= meshes[3 * a + 1].n_vertices;
        snprintf(labels_text[a], sizeof labels_text[a], "%s 2-3: vertex error %.2f", sf_shape_attribute_name(category, a), 100 * err);
        labels[a] = labels_text[a];
    }
    if (ok) sf_flow_shard_free(&sh);
    snprintf(path, sizeof path, "%s/pairs-%s.png", dir, sf_shape_category_name(category));
    if (ok) ok = save_grid(ctx, path, meshes, 3 * SF_FLOW_ATTRIBUTES, 3, 320, 220, NULL, labels);
    if (ok) printf("%s\n", path);
    else fprintf(stderr, "shapeflow: flow data: pair preview: %s\n", ctx->message);
    for (i = 0; i < 3 * SF_FLOW_ATTRIBUTES; i++) sf_mesh_free(&meshes[i]);
    free(flow);
    free(buf.p);
    return ok;
}

/* --- generation ---------------------------------------------------------------------------------- */
typedef struct shard_job {
    const sf_flow_data_options *opts;
    int category;
    const int *shape_ids;
    sf_flow_samples *parts;      /* one per shape */
    sf_result *results;
    char (*messages)[256];
} shard_job;

static void shard_task(void *arg, int task)
{
    shard_job *j = (shard_job *)arg;
    sf_context ctx = {SF_OK, {0}, NULL, NULL, NULL, 0, NULL, NULL, 0, 0};
    j->results[task] = sf_flow_samples_add_shape(&ctx, &j->parts[task], j->opts, j->category, j->shape_ids[task]);
    if (j->results[task] != SF_OK) memcpy(j->messages[task], ctx.message, sizeof ctx.message);
    sf_context_release(&ctx);
}

/* Shapes ids[0 .. n) of a category (n <= 64), one a task on the pool (or serially), joined in
   order into *all: the samples of one shard. On failure prints the first message, returns 0. */
static int make_shard(sf_context *ctx, sf_thread_pool *pool, const sf_flow_data_options *o, int category, const int *ids,
                      int n, sf_flow_samples *all, const char *who)
{
    sf_flow_samples parts[64];
    sf_result results[64];
    char messages[64][256];
    shard_job job;
    int q, ok = 1;
    memset(parts, 0, sizeof parts);
    memset(all, 0, sizeof *all);
    job.opts = o; job.category = category; job.shape_ids = ids;
    job.parts = parts; job.results = results; job.messages = messages;
    if (pool) sf_thread_pool_parallel_for(pool, n, shard_task, &job);
    else for (q = 0; q < n; q++) shard_task(&job, q);
    for (q = 0; q < n && ok; q++)
        if (results[q] != SF_OK) { fprintf(stderr, "shapeflow: %s: %s\n", who, messages[q]); ok = 0; }
    for (q = 0; q < n && ok; q++)
        if (sf_flow_samples_append(ctx, all, &parts[q]) != SF_OK) { fprintf(stderr, "shapeflow: %s: %s\n", who, ctx->message); ok = 0; }
    for (q = 0; q < n; q++) sf_flow_samples_free(&parts[q]);
    if (!ok) sf_flow_samples_free(all);
    return ok;
}

/* the options as JSON: written once into DIR/dataset.json, compared on every rerun */
static void options_json(char *buf, size_t size, const sf_flow_data_options *o, int first, int last, int per_shard)
{
    snprintf(buf, size,
             "{\"format\":\"shapeflow-flow-dataset/1\",\"categories\":\"%s..%s\",\"res\":%d,\"basis\":\"%s\",\"types\":%d,"
             "\"augment\":%d,\"n_points\":%d,\"n_train_eval\":%d,\"n_fit_points\":%d,\"n_cameras\":%d,\"scan_stride\":%d,"
             "\"jitter\":%g,\"fit_damping\":%g,\"fit_smoothness\":%g,\"fit_tolerance\":%g,\"shapes\":%d,\"seed\":%llu,\"per_shard\":%d}\n",
             sf_shape_category_name(first), sf_shape_category_name(last), o->res, sf_ffd_basis_name(o->basis), o->types, o->augment,
             o->n_points, o->n_train_eval, o->n_fit_points, o->n_cameras, o->scan_stride, (double)o->jitter, o->fit.damping,
             o->fit.smoothness, o->fit.tolerance, o->n_shapes,
             (unsigned long long)o->seed, per_shard);
}

static int file_exists(const char *path) { struct stat st; return stat(path, &st) == 0; }

int cmd_flow_data(int argc, char **argv)
{
    sf_flow_data_options o;
    sf_context ctx = {SF_OK, {0}, NULL, NULL, NULL, 0, NULL, NULL, 0, 0};
    sf_thread_pool *pool = NULL;
    const char *dir = NULL;
    const volatile sig_atomic_t *stop;
    int first = 0, last = SF_SHAPE_CATEGORY_COUNT - 1, threads = 2, per_shard = 4, preview = 0, preview_only = 0, i, c;
    long long total_samples = 0, total_flows = 0, shards_done = 0, shards_skipped = 0;
    double bytes = 0, t0, elapsed;
    char manifest[1024], path[1024];
    memset(&o, 0, sizeof o);
    o.res = 32; o.augment = 7; o.n_shapes = 400; o.seed = 1;
    for (i = 2; i < argc; i++) {
        const char *a = argv[i];
        int has = i + 1 < argc;
        if (is_help(a)) { fputs(flow_data_help, stdout); return EXIT_OK; }
        else if (strcmp(a, "-o") == 0 && has) dir = argv[++i];
        else if (strcmp(a, "--category") == 0 && has) { if (!parse_category_arg(argv[++i], &first, &last)) return usage_error("flow data: unknown category '%s' (car, shoe, chair, airplane, all)", argv[i]); }
        else if (strcmp(a, "--res") == 0 && has) { o.res = parse_count(argv[++i]); if (o.res != 16 && o.res != 32 && o.res != 64) return usage_error("flow data: --res '%s' (16, 32 or 64)", argv[i]); }
        else if (strcmp(a, "--shapes") == 0 && has) { if ((o.n_shapes = parse_count(argv[++i])) < 1) return usage_error("flow data: bad --shapes '%s'", argv[i]); }
        else if (strcmp(a, "--types") == 0 && has) { if (!flow_parse_types(argv[++i], &o.types)) return usage_error("flow data: --types '%s' (a list of mesh, points, scan)", argv[i]); }
        else if (strcmp(a, "--augment") == 0 && has) { char *e; long v = strtol(argv[++i], &e, 10); if (*e || v < 0 || v > 64) return usage_error("flow data: --augment '%s' (0..64)", argv[i]); o.augment = (int)v; }
        else if (strcmp(a, "--seed") == 0 && has) { char *e; o.seed = strtoull(argv[++i], &e, 10); if (*e || !*argv[i]) return usage_error("flow data: bad --seed '%s'", argv[i]); }
        else if (strcmp(a, "--basis") == 0 && has) { int b = sf_ffd_basis_from_name(argv[++i]); if (b < 0) return usage_error("flow data: --basis '%s' (bspline, bernstein)", argv[i]); o.basis = (sf_ffd_basis)b; }
        else if (strcmp(a, "--train-points") == 0 && has) { if ((o.n_train_eval = parse_count(argv[++i])) < 1 || o.n_train_eval > 4096) return usage_error("flow data: --train-points '%s' (1..4096)", argv[i]); }
        else if (strcmp(a, "--per-shard") == 0 && has) { if ((per_shard = parse_count(argv[++i])) < 1 || per_shard > 64) return usage_error("flow data: --per-shard '%s' (1..64)", argv[i]); }
        else if (strcmp(a, "--threads") == 0 && has) { if ((threads = parse_count(argv[++i])) < 1 || threads > 256) return usage_error("flow data: bad --threads '%s'", argv[i]); }
        else if (strcmp(a, "--preview") == 0) preview = 1;
        else if (strcmp(a, "--preview-only") == 0) preview = preview_only = 1;
        else return usage_error("flow data: unknown option '%s'", a);
    }
    if (!dir) return usage_error("flow data: -o DIR is required%s", "");
    if (!make_dir(dir)) return EXIT_FAILED;
    if (preview)
        for (c = first; c <= last; c++) {
            sf_flow_data_options ro;
            if (!write_previews(&ctx, dir, c, o.seed, o.n_shapes)) return EXIT_FAILED;
            if (sf_flow_data_options_resolve(&ctx, &o, &ro) != SF_OK) return fail_ctx(&ctx);
            if (!write_pair_preview(&ctx, dir, c, &ro)) return EXIT_FAILED;
        }
    if (preview_only) { sf_context_release(&ctx); return EXIT_OK; }
    /* the defaults the library takes, so that the manifest states them */
    if (sf_flow_data_options_resolve(&ctx, &o, &o) != SF_OK) return fail_ctx(&ctx);
    options_json(manifest, sizeof manifest, &o, first, last, per_shard);
    snprintf(path, sizeof path, "%s/dataset.json", dir);
    if (file_exists(path)) {
        unsigned char *old = NULL;
        size_t size = 0;
        if (sf_read_file(&ctx, path, &old, &size) != SF_OK) return fail_ctx(&ctx);
        if (size != strlen(manifest) || memcmp(old, manifest, size) != 0) {
            fprintf(stderr, "shapeflow: flow data: %s was made with other options:\n  %.*s  now asked:\n  %s"
                            "  use another -o DIR (nothing was changed)\n", path, (int)size, (const char *)old, manifest);
            free(old);
            return EXIT_FAILED;
        }
        free(old);
    } else {
        FILE *f = fopen(path, "wb");
        if (!f || fputs(manifest, f) < 0 || fclose(f) != 0) { fprintf(stderr, "shapeflow: cannot write %s\n", path); return EXIT_FAILED; }
    }
    if (threads > 1) pool = sf_thread_pool_create(threads);
    stop = cli_catch_stop();
    t0 = now_seconds();
    for (c = first; c <= last && !*stop; c++) {
        int split, n_split[3] = {0, 0, 0}, *ids[3], s;
        cli_progress progress;
        char label[64];
        snprintf(path, sizeof path, "%s/%s", dir, sf_shape_category_name(c));
        if (!make_dir(path)) return EXIT_FAILED;
        for (split = 0; split < 3; split++)
            if (!(ids[split] = (int *)malloc(sizeof(int) * (size_t)o.n_shapes))) { fprintf(stderr, "shapeflow: out of memory\n"); return EXIT_FAILED; }
        {
            int32_t *of = (int32_t *)malloc(sizeof(int32_t) * (size_t)o.n_shapes);
            if (!of || sf_flow_splits(&ctx, o.seed, c, o.n_shapes, of) != SF_OK) { free(of); return fail_ctx(&ctx); }
            for (s = 0; s < o.n_shapes; s++) ids[of[s]][n_split[of[s]]++] = s;
            free(of);
        }
        snprintf(label, sizeof label, "flow data %s", sf_shape_category_name(c));
        cli_progress_start(&progress, label, (double)o.n_shapes, "shapes");
        {
            int done_shapes = 0;
            for (split = 0; split < 3 && !*stop; split++) {
                int k;
                for (k = 0; k * per_shard < n_split[split] && !*stop; k++) {
                    int n = n_split[split] - k * per_shard < per_shard ? n_split[split] - k * per_shard : per_shard;
                    sf_flow_samples all;
                    snprintf(path, sizeof path, "%s/%s/%s-%04d.safetensors", dir, sf_shape_category_name(c), sf_flow_split_name(split), k);
                    if (file_exists(path)) {
                        sf_flow_shard sh;
                        if (sf_flow_shard_load(&ctx, path, &sh) == SF_OK) {
                            total_samples += sh.n; total_flows += sh.n_flows;
                            sf_flow_shard_free(&sh);
                            shards_skipped++;
                            done_shapes += n;
                            cli_progress_update(&progress, done_shapes, "skipped finished shards");
                            continue;
                        }
                        fprintf(stderr, "shapeflow: flow data: %s is unreadable (%s); making it again\n", path, ctx.message);
                    }
                    if (!make_shard(&ctx, pool, &o, c, ids[split] + k * per_shard, n, &all, "flow data")) return EXIT_FAILED;
                    if (sf_flow_samples_write(&ctx, path, &all, o.basis) != SF_OK) return fail_ctx(&ctx);
                    {
                        struct stat st;
                        if (stat(path, &st) == 0) bytes += (double)st.st_size;
                    }
                    total_samples += all.n; total_flows += all.n_flows;
                    shards_done++;
                    sf_flow_samples_free(&all);
                    done_shapes += n;
                    cli_progress_update(&progress, done_shapes, NULL);
                }
            }
            cli_progress_end(&progress, done_shapes, NULL);
        }
        for (split = 0; split < 3; split++) free(ids[split]);
    }
    elapsed = now_seconds() - t0;
    printf("%lld samples (%lld fitted flows) in %s: %lld shards written, %lld already there; %.1f s",
           total_samples, total_flows, dir, shards_done, shards_skipped, elapsed);
    if (shards_done) printf(", %.1f MB written", bytes / 1e6);
    printf("\n");
    sf_thread_pool_destroy(pool);
    sf_context_release(&ctx);
    if (*stop) { fprintf(stderr, "shapeflow: flow data: stopped; rerun the same command to go on\n"); return EXIT_FAILED; }
    return EXIT_OK;
}

/* --- statistics ------------------------------------------------------------------------------------ */
/* the best affine map p -> A p + b of n pairs (least squares, in double): mean residual */
static double affine_residual(const float *src, const float *dst, int64_t n)
{
    double M[4][4] = {{0}}, B[4][3] = {{0}}, X[4][3];
    int64_t i;
    int r, c, k;
    double sum = 0;
    for (i = 0; i < n; i++) {
        double x[4] = {src[3 * i], src[3 * i + 1], src[3 * i + 2], 1};
        for (r = 0; r < 4; r++) { for (c = 0; c < 4; c++) M[r][c] += x[r] * x[c]; for (k = 0; k < 3; k++) B[r][k] += x[r] * dst[3 * i + k]; }
    }
    for (r = 0; r < 4; r++) M[r][r] += 1e-12;       /* flat point sets (a scan of a plane) stay solvable */
    /* Gauss-Jordan with partial pivoting on the 4 x 4 normal equations */
    for (c = 0; c < 4; c++) {
        int p = c;
        for (r = c + 1; r < 4; r++) if (fabs(M[r][c]) > fabs(M[p][c])) p = r;
        for (k = 0; k < 4; k++) { double t = M[c][k]; M[c][k] = M[p][k]; M[p][k] = t; }
        for (k = 0; k < 3; k++) { double t = B[c][k]; B[c][k] = B[p][k]; B[p][k] = t; }
        for (r = 0; r < 4; r++) {
            double f;
            if (r == c || M[c][c] == 0) continue;
            f = M[r][c] / M[c][c];
            for (k = 0; k < 4; k++) M[r][k] -= f * M[c][k];
            for (k = 0; k < 3; k++) B[r][k] -= f * B[c][k];
        }
    }
    for (r = 0; r < 4; r++) for (k = 0; k < 3; k++) X[r][k] = M[r][r] != 0 ? B[r][k] / M[r][r] : 0;
    for (i = 0; i < n; i++) {
        double e2 = 0;
        for (k = 0; k < 3; k++) {
            double y = X[3][k] + X[0][k] * src[3 * i] + X[1][k] * src[3 * i + 1] + X[2][k] * src[3 * i + 2] - dst[3 * i + k];
            e2 += y * y;
        }
        sum += sqrt(e2);
    }
    return n ? sum / (double)n : 0;
}

static int list_shards(const char *dir, const char *category, const char *split, char paths[][1024], int max)
{
    int k, n = 0;
    for (k = 0; n < max; k++) {
        snprintf(paths[n], 1024, "%s/%s/%s-%04d.safetensors", dir, category, split, k);
        if (!file_exists(paths[n])) break;
        n++;
    }
    return n;
}

int cmd_flow_stats(int argc, char **argv)
{
    sf_context ctx = {SF_OK, {0}, NULL, NULL, NULL, 0, NULL, NULL, 0, 0};
    const char *dir = NULL;
    int first = 0, last = SF_SHAPE_CATEGORY_COUNT - 1, json = 0, i, c, only_type = -1, header = 0;
    char (*paths)[1024] = (char (*)[1024])malloc(4096 * 1024);
    if (!paths) { fprintf(stderr, "shapeflow: out of memory\n"); return EXIT_FAILED; }
    for (i = 2; i < argc; i++) {
        if (is_help(argv[i])) { fputs(flow_stats_help, stdout); return EXIT_OK; }
        else if (strcmp(argv[i], "--json") == 0) json = 1;
        else if (strcmp(argv[i], "--category") == 0 && i + 1 < argc) { if (!parse_category_arg(argv[++i], &first, &last)) return usage_error("flow stats: unknown category '%s'", argv[i]); }
        else if (strcmp(argv[i], "--type") == 0 && i + 1 < argc) {
            int m;
            if (!flow_parse_types(argv[++i], &m) || (m & (m - 1))) return usage_error("flow stats: --type '%s' (one of mesh, points, scan)", argv[i]);
            for (only_type = 0; !(m & (1 << only_type)); only_type++) {}
        }
        else if (argv[i][0] == '-') return usage_error("flow stats: unknown option '%s'", argv[i]);
        else if (!dir) dir = argv[i];
        else return usage_error("flow stats: one DIR only ('%s')", argv[i]);
    }
    if (!dir) { fputs(flow_stats_help, stderr); return EXIT_USAGE; }
    for (c = first; c <= last; c++) {
        const char *cname = sf_shape_category_name(c);
        int n_train = list_shards(dir, cname, "train", paths, 4096), n_test, s, R = 0, a;
        if (n_train == 4096) { fprintf(stderr, "shapeflow: flow stats: more than 4096 training shards of %s; use fewer, larger shards (--per-shard)\n", cname); return EXIT_FAILED; }
        float *mean[SF_FLOW_ATTRIBUTES][2];
        double count[SF_FLOW_ATTRIBUTES][2];
        double e_id[SF_FLOW_ATTRIBUTES], e_aff[SF_FLOW_ATTRIBUTES], e_mf[SF_FLOW_ATTRIBUTES], e_floor[SF_FLOW_ATTRIBUTES], e_fit[SF_FLOW_ATTRIBUTES];
        double outside[SF_FLOW_ATTRIBUTES], pts[SF_FLOW_ATTRIBUTES], n_pairs[SF_FLOW_ATTRIBUTES];
        sf_cube cube;
        sf_ffd_basis basis = SF_FFD_BSPLINE;
        size_t nv = 0;
        float *flow = NULL, *moved = NULL;
        if (n_train == 0) { if (first == last) { fprintf(stderr, "shapeflow: flow stats: no training shards for %s in %s\n", cname, dir); return EXIT_FAILED; } continue; }
        memset(mean, 0, sizeof mean); memset(count, 0, sizeof count);
        memset(e_id, 0, sizeof e_id); memset(e_aff, 0, sizeof e_aff); memset(e_mf, 0, sizeof e_mf); memset(e_floor, 0, sizeof e_floor);
        memset(e_fit, 0, sizeof e_fit); memset(outside, 0, sizeof outside); memset(pts, 0, sizeof pts); memset(n_pairs, 0, sizeof n_pairs);
        sf_shape_category_cube(c, &cube);
        /* the mean training flow per (attribute, direction): each fitted flow once, unaugmented */
        for (s = 0; s < n_train; s++) {
            sf_flow_shard sh;
            int q;
            if (sf_flow_shard_load(&ctx, paths[s], &sh) != SF_OK) return fail_ctx(&ctx);
            if (!R) {
                R = sh.res; basis = sh.basis; nv = (size_t)R * R * R;
                flow = (float *)malloc(3 * nv * sizeof(float));
                for (a = 0; a < SF_FLOW_ATTRIBUTES; a++) { mean[a][0] = (float *)calloc(3 * nv, sizeof(float)); mean[a][1] = (float *)calloc(3 * nv, sizeof(float)); }
            }
            if (sh.res != R) { fprintf(stderr, "shapeflow: flow stats: %s has res %d, others %d\n", paths[s], sh.res, R); return EXIT_FAILED; }
            for (q = 0; q < sh.n; q++) {
                const int32_t *inf = sh.info + 7 * (size_t)q;
                int d = inf[4] > 0 ? 1 : 0;
                size_t v;
                if (inf[6] != SF_FLOW_AUG_NONE || inf[5] != SF_FLOW_DATA_MESH) continue;   /* one sample per flow */
                if (sf_flow_shard_sample(&ctx, &sh, q, NULL, NULL, flow) != SF_OK) return fail_ctx(&ctx);
                for (v = 0; v < 3 * nv; v++) mean[inf[2]][d][v] += flow[v];
                count[inf[2]][d] += 1;
            }
            sf_flow_shard_free(&sh);
        }
        for (a = 0; a < SF_FLOW_ATTRIBUTES; a++) {
            int d;
            size_t v;
            for (d = 0; d < 2; d++) if (count[a][d] > 0) for (v = 0; v < 3 * nv; v++) mean[a][d][v] /= (float)count[a][d];
        }
        n_test = list_shards(dir, cname, "test", paths, 4096);
        if (n_test == 4096) { fprintf(stderr, "shapeflow: flow stats: more than 4096 test shards of %s\n", cname); return EXIT_FAILED; }
        {
            sf_flow_field mf, fit;
            memset(&mf, 0, sizeof mf); memset(&fit, 0, sizeof fit);
            if (sf_flow_field_alloc(&ctx, &mf, R, &cube, basis) != SF_OK || sf_flow_field_alloc(&ctx, &fit, R, &cube, basis) != SF_OK) return fail_ctx(&ctx);
            moved = (float *)malloc(3 * sizeof(float) * 65536);
            for (s = 0; s < n_test; s++) {
                sf_flow_shard sh;
                int q;
                if (sf_flow_shard_load(&ctx, paths[s], &sh) != SF_OK) return fail_ctx(&ctx);
                for (q = 0; q < sh.n; q++) {
                    const int32_t *inf = sh.info + 7 * (size_t)q;
                    int64_t e0 = sh.eval_offset[q], e1 = sh.eval_offset[q + 1], k, n = e1 - e0;
                    const float *src = sh.eval_src + 3 * e0, *dst = sh.eval_dst + 3 * e0;
                    double sid = 0, smf = 0;
                    a = inf[2];
                    if (n <= 0 || n > 65536 || (only_type >= 0 && inf[5] != only_type)) continue;
                    sf_flow_field_from_channels(&mf, mean[a][inf[4] > 0 ? 1 : 0]);
                    if (sf_ffd_apply(&ctx, &mf, src, (int)n, moved) != SF_OK) return fail_ctx(&ctx);
                    for (k = 0; k < n; k++) {
                        double dx = src[3 * k] - dst[3 * k], dy = src[3 * k + 1] - dst[3 * k + 1], dz = src[3 * k + 2] - dst[3 * k + 2];
                        double mx = moved[3 * k] - dst[3 * k], my = moved[3 * k + 1] - dst[3 * k + 1], mz = moved[3 * k + 2] - dst[3 * k + 2];
                        int j;
                        sid += sqrt(dx * dx + dy * dy + dz * dz);
                        smf += sqrt(mx * mx + my * my + mz * mz);
                        for (j = 0; j < 3; j++) if (dst[3 * k + j] < cube.lo[j] || dst[3 * k + j] > cube.hi[j]) { outside[a] += 1; break; }
                    }
                    pts[a] += (double)n;
                    e_id[a] += sid / (double)n;
                    e_mf[a] += smf / (double)n;
                    e_aff[a] += affine_residual(src, dst, n);
                    e_floor[a] += sh.eval_residual[q];
                    e_fit[a] += sh.fit_rms[sh.flow_index[q]];
                    n_pairs[a] += 1;
                }
                sf_flow_shard_free(&sh);
            }
            sf_flow_field_free(&mf); sf_flow_field_free(&fit);
        }
        if (!json && !header++)
            printf("%-9s %-12s %7s %7s %9s %7s %8s %7s %9s\n", "category", "attribute", "step", "affine", "meanflow", "floor", "outside", "pairs", "fit_rms");
        for (a = 0; a < SF_FLOW_ATTRIBUTES; a++) {
            double np = n_pairs[a] > 0 ? n_pairs[a] : 1, edge = cube.hi[0] - cube.lo[0], u = 100.0 / edge;
            if (json)
                printf("{\"category\":\"%s\",\"attribute\":\"%s\",\"res\":%d,\"pairs\":%.0f,\"step\":%.3f,\"affine\":%.3f,\"meanflow\":%.3f,"
                       "\"floor\":%.3f,\"fit_rms\":%.3f,\"outside\":%.6f}\n", cname, sf_shape_attribute_name(c, a), R, n_pairs[a],
                       e_id[a] / np * u, e_aff[a] / np * u, e_mf[a] / np * u, e_floor[a] / np * u, e_fit[a] / np * u, pts[a] > 0 ? outside[a] / pts[a] : 0);
            else
                printf("%-9s %-12s %7.2f %7.2f %9.2f %7.2f %8.5f %7.0f %9.2f\n", cname, sf_shape_attribute_name(c, a), e_id[a] / np * u,
                       e_aff[a] / np * u, e_mf[a] / np * u, e_floor[a] / np * u, pts[a] > 0 ? outside[a] / pts[a] : 0, n_pairs[a], e_fit[a] / np * u);
            free(mean[a][0]); free(mean[a][1]);
        }
        free(flow); free(moved);
    }
    free(paths);
    sf_context_release(&ctx);
    return EXIT_OK;
}

int cmd_flow_attributes(int argc, char **argv)
{
    int first = 0, last = SF_SHAPE_CATEGORY_COUNT - 1, markdown = 0, i, c, a, j;
    for (i = 2; i < argc; i++) {
        if (is_help(argv[i])) { fputs(flow_attributes_help, stdout); return EXIT_OK; }
        else if (strcmp(argv[i], "--markdown") == 0) markdown = 1;
        else if (strcmp(argv[i], "--category") == 0 && i + 1 < argc) { if (!parse_category_arg(argv[++i], &first, &last)) return usage_error("flow attributes: unknown category '%s'", argv[i]); }
        else return usage_error("flow attributes: unknown option '%s'", argv[i]);
    }
    if (markdown) printf("| category | attribute | what it moves, level 0 -> 5 (cube units, ratios, exponents) |\n|---|---|---|\n");
    for (c = first; c <= last; c++)
        for (a = 0; a < SF_FLOW_ATTRIBUTES; a++) {
            int any = 0;
            if (markdown) printf("| %s | %s | ", sf_shape_category_name(c), sf_shape_attribute_name(c, a));
            else printf("%-9s %-12s", sf_shape_category_name(c), sf_shape_attribute_name(c, a));
            for (j = 0; j < sf_shape_n_params(c); j++) {
                float d = sf_shape_attribute_delta(c, a, j);
                if (d == 0) continue;
                printf("%s%s %+.3g", any ? ", " : (markdown ? "" : " "), sf_shape_param_name(c, j), (double)d);
                any = 1;
            }
            printf(markdown ? " |\n" : "\n");
        }
    return EXIT_OK;
}

/* --- bench dataset ------------------------------------------------------------------------------------ */
int bench_dataset(int argc, char **argv)
{
    int threads = 2, shapes = 4, res = 32, i, q, c;
    sf_context ctx = {SF_OK, {0}, NULL, NULL, NULL, 0, NULL, NULL, 0, 0};
    sf_thread_pool *pool = NULL;
    sf_flow_data_options o;
    sf_flow_samples all;
    int ids[64];
    double t0, gen, tw, tr;
    char tmp[256];
    for (i = 2; i < argc; i++) {
        if (is_help(argv[i])) { printf("usage: shapeflow bench dataset [--res R] [--shapes N] [--threads T]\n"); return EXIT_OK; }
        else if (strcmp(argv[i], "--threads") == 0 && i + 1 < argc) { if ((threads = parse_count(argv[++i])) < 1 || threads > 256) return usage_error("bench dataset: bad --threads '%s'", argv[i]); }
        else if (strcmp(argv[i], "--shapes") == 0 && i + 1 < argc) { if ((shapes = parse_count(argv[++i])) < 1 || shapes > 64) return usage_error("bench dataset: --shapes '%s' (1..64)", argv[i]); }
        else if (strcmp(argv[i], "--res") == 0 && i + 1 < argc) { res = parse_count(argv[++i]); if (res != 16 && res != 32 && res != 64) return usage_error("bench dataset: --res '%s'", argv[i]); }
        else return usage_error("bench dataset: unknown option '%s'", argv[i]);
    }
    {
        const char *t = getenv("TMPDIR");
        snprintf(tmp, sizeof tmp, "%s/shapeflow-bench-dataset-%ld.safetensors", t && *t ? t : "/tmp", (long)getpid());
    }
    memset(&o, 0, sizeof o);
    o.res = res; o.augment = 7; o.n_shapes = 1000; o.seed = 1;
    if (threads > 1) pool = sf_thread_pool_create(threads);
    /* training shapes (augmented) of each category, one a task */
    for (c = 0; c < SF_SHAPE_CATEGORY_COUNT; c++) {
        for (i = 0, q = 0; q < shapes && i < o.n_shapes; i++)
            if (sf_flow_split_of(o.seed, c, o.n_shapes, i) == SF_FLOW_SPLIT_TRAIN) ids[q++] = i;
        t0 = now_seconds();
        if (!make_shard(&ctx, pool, &o, c, ids, shapes, &all, "bench dataset")) return EXIT_FAILED;
        gen = now_seconds() - t0;           /* the shapes and their joining into one shard */
        t0 = now_seconds();
        if (sf_flow_samples_write(&ctx, tmp, &all, o.basis) != SF_OK) return fail_ctx(&ctx);
        tw = now_seconds() - t0;
        {
            sf_flow_shard sh;
            size_t nv = (size_t)res * res * res;
            float *vox = (float *)malloc(nv * sizeof(float)), *flow = (float *)malloc(3 * nv * sizeof(float)), it[5];
            struct stat st;
            int reps = 0;
            t0 = now_seconds();
            if (sf_flow_shard_load(&ctx, tmp, &sh) != SF_OK) return fail_ctx(&ctx);
            do {
                for (q = 0; q < sh.n; q++) sf_flow_shard_sample(&ctx, &sh, q, vox, it, flow);
                reps++;
            } while (now_seconds() - t0 < 0.5);
            tr = now_seconds() - t0;
            stat(tmp, &st);
            printf("%-9s R %d, %d shapes, %d threads: %d samples (%d flows) generated in %.2f s = %.1f pairs/s "
                   "(%.2f s a shape); %.0f bytes a sample; write %.3f s; load + read %.0f samples/s\n",
                   sf_shape_category_name(c), res, shapes, threads, all.n, all.n_flows, gen, all.n / gen, gen * (threads < shapes ? threads : shapes) / shapes,
                   (double)st.st_size / all.n, tw, (double)sh.n * reps / tr);
            fflush(stdout);
            sf_flow_shard_free(&sh);
            free(vox); free(flow);
        }
        sf_flow_samples_free(&all);
    }
    remove(tmp);
    sf_thread_pool_destroy(pool);
    sf_context_release(&ctx);
    return EXIT_OK;
}
