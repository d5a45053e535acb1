/* shapeflow flow eval: the paper's Tables 2-4 (mesh, point set, depth scan), the kNN baseline and
   its k sweep, the robustness curves of Fig. 6 d, e and the step-by-step grid of Fig. 5. */
#define _POSIX_C_SOURCE 200809L
#define SF_THREADS   /* the pool's declarations (its code: the implementation, tools/shapeflow.c or build/obj/shapeflow.o) */
#include "cli.h"
#include <errno.h>
#include <math.h>
#include <stdlib.h>
#include <string.h>
#include <sys/stat.h>
#include <sys/types.h>

static const char *flow_eval_help =
    "usage: shapeflow flow eval --data DIR[,DIR2] [--models M1,M2,...] [--knn] [--k 15] [--types mesh,points,scan]\n"
    "                           [--category C|all] [--max-per-type N] [--robustness] [--robust-samples N]\n"
    "                           [--fig5] [--threads T] -o RESULTS_DIR\n"
    "\n"
    "Measures on the test split (shapes no model saw): for every category-attribute and input type the\n"
    "mean distance of the evaluation points (2,048 a sample: random surface points of meshes, the points\n"
    "of point sets and of depth scans) from their true deformed places, in cube edges x 10^-2, for\n"
    "  identity     no deformation\n"
    "  kNN          the k nearest training inputs of the same intention (with their augmentations),\n"
    "               by mean nearest-point distance through k-d trees; their flows blended by 1 / distance\n"
    "  MODELS       each flow model (F1-16 ... F2-32, a fine-tuned F2-32-fm/fp/fs on its own type only)\n"
    "               and synthesis model (S1-32, S2-32: the distance of each true deformed point to the\n"
    "               surface marching cubes recovers from the predicted occupancy; they have no\n"
    "               correspondence, so this is kinder to them than the flows' point-to-point error)\n"
    "  fit floor    the fitted target flow itself (what no network at that lattice can beat)\n"
    "Each model reads the DIR of its resolution (DIR and DIR2 may be 16^3 and 32^3 datasets of the\n"
    "same shapes); kNN, identity and the floor read the first. Writes RESULTS_DIR/table_TYPE.csv and\n"
    ".md (rows category-attribute, a last row mean, each row's best marked), knn_sweep.csv (k = 3..25),\n"
    "and knn.json (database sizes and query times).\n"
    "  --max-per-type N  at most N test samples a category and type (spread evenly; default all)\n"
    "  --knn-max-entries N  a kNN database of at most N entries a type (every s-th training sample),\n"
    "                    to time queries against a given size\n"
    "  --robustness      Fig. 6 d, e: error against noise and missing-part percentage (0..50% of the\n"
    "                    filled voxels) on mesh inputs, for kNN and the F2-32 and S2-32 models given:\n"
    "                    robust_noise.csv, robust_missing.csv and .svg plots (--robust-samples, default 60)\n"
    "  --fig5            fig5_CATEGORY.png: rows mesh, point set and scan inputs of one test shape,\n"
    "                    columns steps 0..3 of one attribute, by the best flow model given\n";

#define EVAL_MAX_MODELS 16
#define EVAL_MAX_DIRS 4
#define EVAL_MAX_K 25
#define EVAL_COLS (EVAL_MAX_MODELS + 4)

typedef struct eval_model {
    char path[1024], label[32], column[32];
    sf_flow_model m;
    int dir;                     /* which dataset it reads */
    int synthesis;
    int only_type;               /* fine-tuned on one type: evaluated there only; -1 all */
} eval_model;

typedef struct eval_data {
    char path[1024];   /* printed with %.1024s: the bound the compiler checks */
    flow_set train, test;        /* of the category in hand */
    int res, loaded_train;
} eval_data;


static int make_dir(const char *path)
{
    if (mkdir(path, 0777) == 0 || errno == EEXIST) return 1;
    fprintf(stderr, "shapeflow: cannot create %s: %s\n", path, strerror(errno));
    return 0;
}

/* "F2-32", or "F2-32-fs" for a model fine-tuned on scans alone */
static void model_label(const char *path, eval_model *e, sf_context *ctx)
{
    unsigned char *bytes;
    size_t size;
    sf_safetensors st;
    const char *ft = NULL;
    int t, n = 0, last = -1;
    snprintf(e->label, sizeof e->label, "%s", sf_flow_arch_name(e->m.net.arch));
    e->only_type = -1;
    if (sf_read_file(ctx, path, &bytes, &size) == SF_OK) {
        if (sf_safetensors_parse(ctx, bytes, size, &st) == SF_OK) {
            ft = sf_flow_model_meta(&st, "finetuned_from");
            if (ft) {
                for (t = 0; t < SF_FLOW_DATA_TYPE_COUNT; t++) if (e->m.types & (1 << t)) { n++; last = t; }
                if (n == 1) {
                    snprintf(e->label, sizeof e->label, "%s-f%c", sf_flow_arch_name(e->m.net.arch), sf_flow_data_type_name(last)[0]);
                    e->only_type = last;
                } else snprintf(e->label, sizeof e->label, "%s-f", sf_flow_arch_name(e->m.net.arch));
            }
            sf_safetensors_free(&st);
        }
        free(bytes);
    }
    memcpy(e->column, e->label, sizeof e->column);   /* both char[32] */
    if (e->only_type >= 0) snprintf(e->column, sizeof e->column, "%s-f*", sf_flow_arch_name(e->m.net.arch));
}

/* the column order of the paper's tables */
static int column_rank(const char *c)
{
    static const char *order[] = {"identity", "kNN", "S1-32", "S2-32", "F1-16", "F2-16", "F1-32", "F2-32"};
    int i;
    for (i = 0; i < 8; i++) if (strcmp(c, order[i]) == 0) return i;
    if (strcmp(c, "fit floor") == 0) return 100;
    return 50;
}

/* --- the kNN database: every training sample of one type, its points and its flow's id ------------ */
typedef struct knn_db {
    sf_flow_knn knn;
    int type;
    double build_s;
} knn_db;

/* The input points of training sample q: its own evaluation points when it has them; an augmented
   copy takes its unaugmented source's, turned and shifted like its voxels (MOVED) or kept where its
   own occupancy is filled (PART_REMOVED, JITTER). n = 0 when there is no source. */
static int train_points(const sf_flow_shard *sh, int q, const float *vox, float *pts, int max)
{
    const int32_t *inf = sh->info + 7 * (size_t)q;
    int R = sh->res, n = 0, src = q, j;
    int64_t e0, e1, k;
    double h = (sh->cube.hi[0] - sh->cube.lo[0]) / R;
    if (inf[6] != SF_FLOW_AUG_NONE) {
        src = -1;
        for (j = 0; j < sh->n && src < 0; j++) {
            const int32_t *b = sh->info + 7 * (size_t)j;
            if (b[6] == SF_FLOW_AUG_NONE && b[1] == inf[1] && b[2] == inf[2] && b[3] == inf[3] && b[4] == inf[4] && b[5] == inf[5]) src = j;
        }
        if (src < 0) return 0;
    }
    e0 = sh->eval_offset[src];
    e1 = sh->eval_offset[src + 1];
    for (k = e0; k < e1 && n < max; k++) {
        const float *p = sh->eval_src + 3 * k;
        float g[3], out[3];
        int c;
        for (c = 0; c < 3; c++) g[c] = (float)((p[c] - sh->cube.lo[c]) / h - 0.5);   /* lattice coordinates */
        if (inf[6] == SF_FLOW_AUG_MOVED) {
            const int32_t *tr = sh->transform + 4 * (size_t)q;
            int t;
            for (t = 0; t < (tr[0] & 3); t++) { float a = g[0]; g[0] = g[2]; g[2] = (float)(R - 1) - a; }   /* (a, b, c) -> (c, b, R-1-a) */
            g[0] += (float)tr[1]; g[1] += (float)tr[2]; g[2] += (float)tr[3];
        }
        for (c = 0; c < 3; c++) out[c] = (float)(sh->cube.lo[c] + (g[c] + 0.5) * h);
        if (inf[6] != SF_FLOW_AUG_NONE) {
            int a = (int)floor((out[0] - sh->cube.lo[0]) / h), b = (int)floor((out[1] - sh->cube.lo[1]) / h), cc = (int)floor((out[2] - sh->cube.lo[2]) / h);
            if (a < 0 || b < 0 || cc < 0 || a >= R || b >= R || cc >= R) continue;
            if (vox[((size_t)a * R + b) * R + cc] == 0.0f) continue;
        }
        memcpy(pts + 3 * (size_t)n, out, sizeof out);
        n++;
    }
    return n;
}

/* max_entries > 0: every s-th sample of the type only, s chosen to stay within it (to measure
   query times against a database of a given size) */
static int knn_build(sf_context *ctx, knn_db *db, const flow_set *train, int type, int max_entries)
{
    size_t nv = (size_t)train->res * train->res * train->res;
    float *vox = (float *)malloc(sizeof(float) * nv), *pts = (float *)malloc(sizeof(float) * 3 * 65536), intent[SF_FLOW_ATTRIBUTES];
    int i, ok = 1, n_type = 0, stride = 1, seen = 0;
    double t0 = now_seconds();
    memset(db, 0, sizeof *db);
    db->type = type;
    for (i = 0; i < train->n; i++) n_type += train->shards[train->sample[i].shard].info[7 * (size_t)train->sample[i].index + 5] == type;
    if (max_entries > 0) stride = (n_type + max_entries - 1) / max_entries;
    if (!vox || !pts) { free(vox); free(pts); return 0; }
    for (i = 0; i < train->n && ok; i++) {
        const flow_ref *r = &train->sample[i];
        const sf_flow_shard *sh = &train->shards[r->shard];
        int n;
        if (sh->info[7 * (size_t)r->index + 5] != type) continue;
        if (seen++ % stride) continue;
        if (sf_flow_shard_sample(ctx, sh, r->index, vox, intent, NULL) != SF_OK) { ok = 0; break; }
        n = train_points(sh, r->index, vox, pts, 65536);
        if (n == 0) continue;
        if (sf_flow_knn_add(ctx, &db->knn, pts, n, intent, (int64_t)i) != SF_OK) ok = 0;
    }
    db->build_s = now_seconds() - t0;
    free(vox); free(pts);
    return ok;
}

/* the blend of the first k neighbours' flows (weights 1 / distance over those k), network layout */
static int knn_blend(sf_context *ctx, const flow_set *train, const sf_flow_knn_result *res, int k, float *flow, float *tmp)
{
    size_t n = 3 * (size_t)train->res * train->res * train->res, v;
    double wsum = 0;
    int i;
    if (k > res->n) k = res->n;
    memset(flow, 0, sizeof(float) * n);
    if (k == 0) return 1;
    if (res->distance[0] == 0.0f) k = 1;
    for (i = 0; i < k; i++) wsum += 1.0 / res->distance[i];
    for (i = 0; i < k; i++) {
        const flow_ref *r = &train->sample[res->id[i]];
        float w = k == 1 ? 1.0f : (float)(1.0 / res->distance[i] / wsum);
        if (sf_flow_shard_sample(ctx, &train->shards[r->shard], r->index, NULL, NULL, tmp) != SF_OK) return 0;
        for (v = 0; v < n; v++) flow[v] += w * tmp[v];
    }
    return 1;
}

/* --- synthesis: the surface of the predicted occupancy, and the distance of true points to it ---- */
static double synthesis_error(sf_context *ctx, const float *logits, int R, const sf_cube *cube, const float *dst, int n, int *failed)
{
    sf_mesh mc;
    sf_bvh bvh;
    float origin[3], h = (cube->hi[0] - cube->lo[0]) / R;
    double sum = 0, edge = cube->hi[0] - cube->lo[0];
    int k;
    memset(&mc, 0, sizeof mc);
    memset(&bvh, 0, sizeof bvh);
    for (k = 0; k < 3; k++) origin[k] = cube->lo[k] + 0.5f * h;
    /* logit 0 is occupancy 0.5 */
    if (sf_marching_cubes(ctx, logits, R, R, R, 0.0f, origin, h, &mc) != SF_OK || mc.n_faces == 0 || sf_bvh_build(ctx, &mc, &bvh) != SF_OK) {
        sf_mesh_free(&mc);
        *failed = 1;
        return -1;
    }
    for (k = 0; k < n; k++) {
        sf_ray_hit hit;
        if (sf_bvh_nearest(&bvh, dst + 3 * (size_t)k, 0, &hit)) sum += hit.t;
    }
    sf_bvh_free(&bvh);
    sf_mesh_free(&mc);
    *failed = 0;
    return sum / n * 100.0 / edge;
}

/* --- tables ------------------------------------------------------------------------------------------ */
typedef struct eval_table {
    int n_cols;
    char cols[EVAL_COLS][32];
    int n_rows;
    char rows[SF_SHAPE_CATEGORY_COUNT * SF_FLOW_ATTRIBUTES][48];
    double sum[SF_SHAPE_CATEGORY_COUNT * SF_FLOW_ATTRIBUTES][EVAL_COLS];
    double count[SF_SHAPE_CATEGORY_COUNT * SF_FLOW_ATTRIBUTES][EVAL_COLS];
} eval_table;

static int table_col(eval_table *t, const char *name)
{
    int i;
    for (i = 0; i < t->n_cols; i++) if (strcmp(t->cols[i], name) == 0) return i;
    if (t->n_cols == EVAL_COLS) return -1;
    snprintf(t->cols[t->n_cols], sizeof t->cols[0], "%s", name);
    return t->n_cols++;
}

static int table_row(eval_table *t, const char *name)
{
    int i;
    for (i = 0; i < t->n_rows; i++) if (strcmp(t->rows[i], name) == 0) return i;
    snprintf(t->rows[t->n_rows], sizeof t->rows[0], "%s", name);
    return t->n_rows++;
}

static void table_add(eval_table *t, int row, const char *col, double v)
{
    int c = table_col(t, col);
    if (c < 0 || v < 0) return;
    t->sum[row][c] += v;
    t->count[row][c] += 1;
}

static int table_write(const eval_table *t0, const char *dir, const char *type)
{
    char path[1200];
    FILE *csv, *md;
    eval_table t = *t0;
    int order[EVAL_COLS], i, j, r;
    double mean[EVAL_COLS];
    for (i = 0; i < t.n_cols; i++) order[i] = i;
    for (i = 1; i < t.n_cols; i++)   /* the paper's column order */
        for (j = i; j > 0 && column_rank(t.cols[order[j - 1]]) > column_rank(t.cols[order[j]]); j--) { int x = order[j]; order[j] = order[j - 1]; order[j - 1] = x; }
    snprintf(path, sizeof path, "%s/table_%s.csv", dir, type);
    csv = fopen(path, "w");
    snprintf(path, sizeof path, "%s/table_%s.md", dir, type);
    md = fopen(path, "w");
    if (!csv || !md) { fprintf(stderr, "shapeflow: cannot write the tables in %s\n", dir); if (csv) fclose(csv); if (md) fclose(md); return 0; }
    fprintf(csv, "row");
    fprintf(md, "| %s |", type);
    for (i = 0; i < t.n_cols; i++) { fprintf(csv, ",%s", t.cols[order[i]]); fprintf(md, " %s |", t.cols[order[i]]); }
    fprintf(csv, ",samples\n");
    fprintf(md, " samples |\n|---|");
    for (i = 0; i <= t.n_cols; i++) fprintf(md, "---|");
    fprintf(md, "\n");
    for (i = 0; i < t.n_cols; i++) {
        double s = 0;
        int n = 0;
        for (r = 0; r < t.n_rows; r++) if (t.count[r][order[i]] > 0) { s += t.sum[r][order[i]] / t.count[r][order[i]]; n++; }
        mean[i] = n ? s / n : -1;
    }
    for (r = 0; r <= t.n_rows; r++) {
        double best = 1e300, v[EVAL_COLS], samples = 0;
        const char *name = r < t.n_rows ? t.rows[r] : "mean";
        for (i = 0; i < t.n_cols; i++) {
            int c = order[i];
            v[i] = r < t.n_rows ? (t.count[r][c] > 0 ? t.sum[r][c] / t.count[r][c] : -1) : mean[i];
            if (r < t.n_rows && t.count[r][c] > samples) samples = t.count[r][c];
            /* the best of the methods: not the identity, not the floor (an oracle) */
            if (v[i] >= 0 && strcmp(t.cols[c], "fit floor") != 0 && strcmp(t.cols[c], "identity") != 0 && v[i] < best) best = v[i];
        }
        fprintf(csv, "%s", name);
        fprintf(md, "| %s |", name);
        for (i = 0; i < t.n_cols; i++) {
            int c = order[i], mark = v[i] >= 0 && v[i] == best && strcmp(t.cols[c], "fit floor") != 0 && strcmp(t.cols[c], "identity") != 0;
            if (v[i] < 0) { fprintf(csv, ","); fprintf(md, " |"); continue; }
            fprintf(csv, ",%.4f", v[i]);
            fprintf(md, mark ? " **%.2f** |" : " %.2f |", v[i]);
        }
        if (r < t.n_rows) { fprintf(csv, ",%.0f\n", samples); fprintf(md, " %.0f |\n", samples); }
        else { fprintf(csv, ",\n"); fprintf(md, " |\n"); }
    }
    fclose(csv);
    fclose(md);
    return 1;
}

/* --- corruption inputs for the robustness curves ---------------------------------------------------- */
static long long dataset_seed(const char *dir)
{
    char path[1200], text[2048];
    const char *p;
    snprintf(path, sizeof path, "%s/dataset.json", dir);
    if (!read_text_file(path, text, sizeof text)) return -1;
    p = strstr(text, "\"seed\":");
    return p ? atoll(p + 7) : -1;
}

static int source_mesh(sf_context *ctx, unsigned long long seed, const sf_flow_shard *sh, int q, sf_mesh *m)
{
    const int32_t *inf = sh->info + 7 * (size_t)q;
    sf_shape_params base, p;
    if (sf_flow_base_shape(ctx, seed, inf[0], inf[1], &base) != SF_OK) return 0;
    if (sf_shape_at_level(ctx, &base, inf[2], (float)inf[3], &p) != SF_OK) return 0;
    return sf_shape_build(ctx, &p, m, NULL) == SF_OK;
}

/* corrupted voxels of a mesh input at resolution R (kind 0 noise, 1 missing) and the points a kNN
   query sees: the clean points where the grid is still filled, plus the added voxels' centers */
static int corrupt_input(sf_context *ctx, const sf_mesh *mesh, const float *pts, int n, int R, const sf_cube *cube, int kind,
                         float percent, uint64_t seed, float *vox, float *qpts, int *nq, int max_q)
{
    sf_voxel_grid g;
    sf_voxelize_options vo;
    sf_rng rng;
    float achieved;
    double h = (cube->hi[0] - cube->lo[0]) / R;
    unsigned char *clean = NULL;
    size_t nv = (size_t)R * R * R, v;
    int k;
    memset(&g, 0, sizeof g);
    memset(&vo, 0, sizeof vo);
    vo.res = R; vo.use_cube = 1; vo.cube = *cube;
    sf_rng_seed(&rng, seed, 0x726f62u);
    if (kind == 0) {
        if (sf_voxelize_mesh(ctx, mesh, &vo, &g) != SF_OK) return 0;
        clean = (unsigned char *)malloc(nv);
        if (!clean) { sf_voxel_grid_free(&g); return 0; }
        memcpy(clean, g.occ, nv);
        if (percent > 0 && sf_corrupt_noise(ctx, &g, pts, n, percent, &rng, &achieved) != SF_OK) { free(clean); sf_voxel_grid_free(&g); return 0; }
    } else {
        if (sf_corrupt_missing(ctx, mesh, NULL, NULL, 0, R, cube, percent, &rng, &g, &achieved) != SF_OK) return 0;
    }
    sf_voxel_grid_to_floats(&g, vox);
    *nq = 0;
    for (k = 0; k < n && *nq < max_q; k++) {
        const float *p = pts + 3 * (size_t)k;
        int a = (int)floor((p[0] - cube->lo[0]) / h), b = (int)floor((p[1] - cube->lo[1]) / h), c = (int)floor((p[2] - cube->lo[2]) / h);
        if (a < 0 || b < 0 || c < 0 || a >= R || b >= R || c >= R || !g.occ[((size_t)a * R + b) * R + c]) continue;
        memcpy(qpts + 3 * (size_t)(*nq), p, 12);
        (*nq)++;
    }
    if (clean)
        for (v = 0; v < nv && *nq < max_q; v++)
            if (g.occ[v] && !clean[v]) {
                int a = (int)(v / ((size_t)R * R)), b = (int)(v / R % R), c = (int)(v % R);
                qpts[3 * (size_t)*nq] = (float)(cube->lo[0] + (a + 0.5) * h);
                qpts[3 * (size_t)*nq + 1] = (float)(cube->lo[1] + (b + 0.5) * h);
                qpts[3 * (size_t)*nq + 2] = (float)(cube->lo[2] + (c + 0.5) * h);
                (*nq)++;
            }
    free(clean);
    sf_voxel_grid_free(&g);
    return 1;
}

/* one image under another (same width) */
int cmd_flow_eval(int argc, char **argv)
{
    sf_context ctx = {SF_OK, {0}, NULL, NULL, NULL, 0, NULL, NULL, 0, 0};
    const char *data_s = NULL, *models_s = NULL, *out = NULL;
    int knn = 0, k_main = 15, types = (1 << SF_FLOW_DATA_TYPE_COUNT) - 1, first_cat = 0, last_cat = SF_SHAPE_CATEGORY_COUNT - 1;
    int knn_max = 0, max_per_type = 0, robustness = 0, robust_samples = 60, fig5 = 0, threads = 2, i, j, n_models = 0, n_dirs = 0, rc = EXIT_FAILED, cat_given = 0;
    static eval_model models[EVAL_MAX_MODELS];
    static eval_data dirs[EVAL_MAX_DIRS];
    static eval_table tables[SF_FLOW_DATA_TYPE_COUNT];
    double sweep_sum[SF_FLOW_DATA_TYPE_COUNT][EVAL_MAX_K + 1], sweep_n[SF_FLOW_DATA_TYPE_COUNT];
    double query_s = 0, query_max = 0, n_queries = 0, entries_sum = 0, visited_sum = 0, abandoned_sum = 0;
    double robust[2][6][3], robust_n[2][6][3];
    long long db_entries_max = 0;
    sf_thread_pool *pool = NULL;
    FILE *f;
    char path[1200];
    memset(sweep_sum, 0, sizeof sweep_sum);
    memset(sweep_n, 0, sizeof sweep_n);
    memset(robust, 0, sizeof robust);
    memset(robust_n, 0, sizeof robust_n);
    memset(tables, 0, sizeof tables);
    for (i = 2; i < argc; i++) {
        const char *a = argv[i];
        int more = i + 1 < argc;
        if (is_help(a)) { fputs(flow_eval_help, stdout); return EXIT_OK; }
        else if (strcmp(a, "--data") == 0 && more) data_s = argv[++i];
        else if (strcmp(a, "--models") == 0 && more) models_s = argv[++i];
        else if (strcmp(a, "--knn") == 0) knn = 1;
        else if (strcmp(a, "--knn-max-entries") == 0 && more) { if ((knn_max = parse_count(argv[++i])) < 0) return usage_error("flow eval: bad --knn-max-entries '%s'", argv[i]); }
        else if (strcmp(a, "--k") == 0 && more) { if ((k_main = parse_count(argv[++i])) < 0 || k_main > EVAL_MAX_K) return usage_error("flow eval: --k '%s' (1 to 25)", argv[i]); }
        else if (strcmp(a, "--types") == 0 && more) { if (!flow_parse_types(argv[++i], &types)) return usage_error("flow eval: --types '%s'", argv[i]); }
        else if (strcmp(a, "--category") == 0 && more) {
            const char *c = argv[++i];
            cat_given = 1;
            if (strcmp(c, "all") == 0) { first_cat = 0; last_cat = SF_SHAPE_CATEGORY_COUNT - 1; }
            else if ((first_cat = last_cat = sf_shape_category_from_name(c)) < 0) return usage_error("flow eval: unknown --category '%s'", c);
        }
        else if (strcmp(a, "--max-per-type") == 0 && more) { if ((max_per_type = parse_count(argv[++i])) < 0) return usage_error("flow eval: bad --max-per-type '%s'", argv[i]); }
        else if (strcmp(a, "--robustness") == 0) robustness = 1;
        else if (strcmp(a, "--robust-samples") == 0 && more) { if ((robust_samples = parse_count(argv[++i])) < 0) return usage_error("flow eval: bad --robust-samples '%s'", argv[i]); }
        else if (strcmp(a, "--fig5") == 0) fig5 = 1;
        else if (strcmp(a, "--threads") == 0 && more) { if ((threads = parse_count(argv[++i])) < 0 || threads > 256) return usage_error("flow eval: bad --threads '%s'", argv[i]); }
        else if (strcmp(a, "-o") == 0 && more) out = argv[++i];
        else return usage_error("flow eval: unknown option '%s'", a);
    }
    if (!data_s || !out || (!models_s && !knn)) { fputs(flow_eval_help, stderr); return EXIT_USAGE; }
    /* the datasets and the models */
    {
        const char *p = data_s;
        while (*p) {
            int len = 0;
            while (p[len] && p[len] != ',') len++;
            if (n_dirs == EVAL_MAX_DIRS) return usage_error("flow eval: at most 4 --data dirs ('%s')", data_s);
            snprintf(dirs[n_dirs].path, sizeof dirs[0].path, "%.*s", len, p);
            n_dirs++;
            p += len;
            if (*p == ',') p++;
        }
    }
    if (threads > 1) { pool = sf_thread_pool_create(threads); sf_context_set_thread_pool(&ctx, pool); }
    if (models_s) {
        const char *p = models_s;
        while (*p) {
            int len = 0;
            eval_model *e;
            while (p[len] && p[len] != ',') len++;
            if (n_models == EVAL_MAX_MODELS) { fprintf(stderr, "shapeflow: flow eval: at most %d models\n", EVAL_MAX_MODELS); goto done; }
            e = &models[n_models];
            snprintf(e->path, sizeof e->path, "%.*s", len, p);
            if (sf_flow_model_load(&ctx, e->path, 0, &e->m) != SF_OK) { rc = fail_ctx(&ctx); goto done; }
            n_models++;
            model_label(e->path, e, &ctx);
            for (j = 0; j < n_models - 1; j++)   /* two models of one kind: columns by file name */
                if (strcmp(models[j].column, e->column) == 0 && models[j].m.category == e->m.category && models[j].only_type == e->only_type) {
                    const char *b = strrchr(e->path, '/');
                    snprintf(e->column, sizeof e->column, "%.31s", b ? b + 1 : e->path);
                    memcpy(e->label, e->column, sizeof e->label);
                }
            e->synthesis = e->m.net.out_channels == 1;
            p += len;
            if (*p == ',') p++;
        }
    }
    if (!make_dir(out)) goto done;
    /* the categories: given, or those of the models */
    if (!cat_given && n_models > 0) {
        first_cat = SF_SHAPE_CATEGORY_COUNT; last_cat = -1;
        for (i = 0; i < n_models; i++) { if (models[i].m.category < first_cat) first_cat = models[i].m.category; if (models[i].m.category > last_cat) last_cat = models[i].m.category; }
    }
    for (int c = first_cat; c <= last_cat; c++) {
        const char *cname = sf_shape_category_name(c);
        int any = knn, t;
        for (i = 0; i < n_models; i++) if (models[i].m.category == c) any = 1;
        if (!any) continue;
        /* every dir's test split (and the first's training split for kNN) */
        for (j = 0; j < n_dirs; j++) {
            char probe[1400];
            struct stat st;
            snprintf(probe, sizeof probe, "%.1024s/%s/test-0000.safetensors", dirs[j].path, cname);
            dirs[j].res = 0;
            if (stat(probe, &st) != 0) continue;
            if (!flow_set_load(&ctx, &dirs[j].test, dirs[j].path, cname, "test", types, 1, 0)) goto done;
            dirs[j].res = dirs[j].test.res;
        }
        if (!dirs[0].res) { fprintf(stderr, "shapeflow: flow eval: no %s test shards in %s\n", cname, dirs[0].path); goto done; }
        for (i = 0; i < n_models; i++) {
            if (models[i].m.category != c) continue;
            models[i].dir = -1;
            for (j = 0; j < n_dirs; j++) if (dirs[j].res == models[i].m.net.res && dirs[j].test.basis == models[i].m.basis) { models[i].dir = j; break; }
            if (models[i].dir < 0) { fprintf(stderr, "shapeflow: flow eval: no %d^3 %s test data with the %s basis for %s (--data DIR16,DIR32)\n", models[i].m.net.res, cname, sf_ffd_basis_name(models[i].m.basis), models[i].path); goto done; }
        }
        if (knn && !flow_set_load(&ctx, &dirs[0].train, dirs[0].path, cname, "train", types, 0, 0)) goto done;
        for (t = 0; t < SF_FLOW_DATA_TYPE_COUNT; t++) {
            eval_table *tab = &tables[t];
            knn_db db;
            int idx[65536], n_idx = 0, s, R0 = dirs[0].res;
            float *vox = NULL, *flow = NULL, *tmp = NULL, *moved = NULL, *chw = NULL, *vbatch = NULL, *ibatch = NULL;
            sf_flow_field field0;
            cli_progress bar;
            if (!(types & (1 << t))) continue;
            memset(&db, 0, sizeof db);
            memset(&field0, 0, sizeof field0);
            for (s = 0; s < dirs[0].test.n && n_idx < 65536; s++) {
                const flow_ref *r = &dirs[0].test.sample[s];
                if (dirs[0].test.shards[r->shard].info[7 * (size_t)r->index + 5] == t) idx[n_idx++] = s;
            }
            if (n_idx == 0) continue;
            if (max_per_type > 0 && n_idx > max_per_type) {   /* evenly spread */
                for (s = 0; s < max_per_type; s++) idx[s] = idx[(int64_t)s * n_idx / max_per_type];
                n_idx = max_per_type;
            }
            vox = (float *)malloc(sizeof(float) * 32768 * 8);
            flow = (float *)malloc(sizeof(float) * 3 * 32768);
            tmp = (float *)malloc(sizeof(float) * 3 * 32768);
            moved = (float *)malloc(sizeof(float) * 3 * 65536);
            chw = (float *)malloc(sizeof(float) * 3 * 32768 * 8);
            ibatch = (float *)malloc(sizeof(float) * SF_FLOW_ATTRIBUTES * 8);
            vbatch = vox;
            if (!vox || !flow || !tmp || !moved || !chw || !ibatch || sf_flow_field_alloc(&ctx, &field0, R0, &dirs[0].test.cube, dirs[0].test.basis) != SF_OK) {
                fprintf(stderr, "shapeflow: out of memory\n"); goto done;
            }
            if (knn) {
                if (!knn_build(&ctx, &db, &dirs[0].train, t, knn_max)) { rc = fail_ctx(&ctx); goto done; }
                fprintf(stderr, "flow eval: %s %s kNN database: %d entries, %lld points, built in %.1f s\n", cname, sf_flow_data_type_name(t),
                        db.knn.n_entries, (long long)db.knn.n_points, db.build_s);
                if (db.knn.n_entries > db_entries_max) db_entries_max = db.knn.n_entries;
            }
            cli_progress_start(&bar, "flow eval", n_idx, "samples");
            /* identity, floor and kNN: per sample */
            for (s = 0; s < n_idx; s++) {
                const flow_ref *r = &dirs[0].test.sample[idx[s]];
                const sf_flow_shard *sh = &dirs[0].test.shards[r->shard];
                const int32_t *inf = sh->info + 7 * (size_t)r->index;
                char rowname[48];
                int row;
                double edge = sh->cube.hi[0] - sh->cube.lo[0];
                snprintf(rowname, sizeof rowname, "%s-%s", cname, sf_shape_attribute_name(c, inf[2]));
                row = table_row(tab, rowname);
                table_add(tab, row, "identity", flow_point_error(&ctx, sh, r->index, &field0, NULL, moved));
                if (sh->eval_residual[r->index] >= 0) table_add(tab, row, "fit floor", sh->eval_residual[r->index] * 100.0 / edge);
                if (knn) {
                    sf_flow_knn_result kr;
                    int64_t e0 = sh->eval_offset[r->index], e1 = sh->eval_offset[r->index + 1];
                    float intent[SF_FLOW_ATTRIBUTES];
                    double t0;
                    int kk;
                    if (sf_flow_shard_sample(&ctx, sh, r->index, NULL, intent, NULL) != SF_OK) { rc = fail_ctx(&ctx); goto done; }
                    /* the timed query is the baseline's own (k); the sweep's k = 25 query is apart */
                    t0 = now_seconds();
                    if (sf_flow_knn_query(&ctx, &db.knn, sh->eval_src + 3 * e0, (int)(e1 - e0), intent, k_main, &kr) != SF_OK) { rc = fail_ctx(&ctx); goto done; }
                    t0 = now_seconds() - t0;
                    if (k_main != EVAL_MAX_K && sf_flow_knn_query(&ctx, &db.knn, sh->eval_src + 3 * e0, (int)(e1 - e0), intent, EVAL_MAX_K, &kr) != SF_OK) { rc = fail_ctx(&ctx); goto done; }
                    query_s += t0; if (t0 > query_max) query_max = t0; n_queries++;
                    visited_sum += (double)kr.visited; abandoned_sum += (double)kr.abandoned; entries_sum += db.knn.n_entries;
                    for (kk = 1; kk <= EVAL_MAX_K; kk++) {
                        double e;
                        if (kk != k_main && (kk < 3 || kk % 2 == 0)) continue;   /* the sweep: 3, 5, ..., 25 */
                        if (!knn_blend(&ctx, &dirs[0].train, &kr, kk, flow, tmp)) { rc = fail_ctx(&ctx); goto done; }
                        e = flow_point_error(&ctx, sh, r->index, &field0, flow, moved);
                        if (kk == k_main) table_add(tab, row, "kNN", e);
                        sweep_sum[t][kk] += e;
                    }
                    sweep_n[t] += 1;
                }
                if (s % 16 == 0) cli_progress_update(&bar, s, "identity, floor, kNN");
            }
            /* the models, in batches of 8 */
            for (i = 0; i < n_models; i++) {
                eval_model *e = &models[i];
                eval_data *d;
                int R, C, failed_total = 0;
                size_t nv;
                sf_flow_field fieldm;
                if (e->m.category != c || (e->only_type >= 0 && e->only_type != t)) continue;
                d = &dirs[e->dir];
                R = e->m.net.res; C = e->m.net.out_channels; nv = (size_t)R * R * R;
                memset(&fieldm, 0, sizeof fieldm);
                if (sf_flow_field_alloc(&ctx, &fieldm, R, &d->test.cube, d->test.basis) != SF_OK) { rc = fail_ctx(&ctx); goto done; }
                for (s = 0; s < n_idx; s += 8) {
                    int nb = n_idx - s < 8 ? n_idx - s : 8, b;
                    for (b = 0; b < nb; b++) {
                        const flow_ref *r = &d->test.sample[idx[s + b]];
                        const int32_t *a0 = dirs[0].test.shards[dirs[0].test.sample[idx[s + b]].shard].info + 7 * (size_t)dirs[0].test.sample[idx[s + b]].index;
                        const int32_t *a1 = d->test.shards[r->shard].info + 7 * (size_t)r->index;
                        if (memcmp(a0, a1, 7 * sizeof(int32_t)) != 0) { fprintf(stderr, "shapeflow: flow eval: %s and %s hold different test samples (other shapes or seeds)\n", dirs[0].path, d->path); sf_flow_field_free(&fieldm); goto done; }
                        if (sf_flow_shard_sample(&ctx, &d->test.shards[r->shard], r->index, vbatch + nv * b, ibatch + SF_FLOW_ATTRIBUTES * b, NULL) != SF_OK) { rc = fail_ctx(&ctx); sf_flow_field_free(&fieldm); goto done; }
                    }
                    if (sf_flow_model_predict(&ctx, &e->m, vbatch, ibatch, nb, chw) != SF_OK) { rc = fail_ctx(&ctx); sf_flow_field_free(&fieldm); goto done; }
                    for (b = 0; b < nb; b++) {
                        const flow_ref *r = &d->test.sample[idx[s + b]];
                        const sf_flow_shard *sh = &d->test.shards[r->shard];
                        char rowname[48];
                        double err;
                        snprintf(rowname, sizeof rowname, "%s-%s", cname, sf_shape_attribute_name(c, sh->info[7 * (size_t)r->index + 2]));
                        if (e->synthesis) {
                            int64_t e0 = sh->eval_offset[r->index], e1 = sh->eval_offset[r->index + 1];
                            int failed;
                            err = synthesis_error(&ctx, chw + C * nv * b, R, &sh->cube, sh->eval_dst + 3 * e0, (int)(e1 - e0), &failed);
                            if (failed) { failed_total++; err = flow_point_error(&ctx, sh, r->index, &fieldm, NULL, moved); }   /* no surface: scored as no change */
                        } else err = flow_point_error(&ctx, sh, r->index, &fieldm, chw + 3 * nv * b, moved);
                        table_add(tab, table_row(tab, rowname), e->column, err);
                    }
                    cli_progress_update(&bar, s, e->label);
                }
                if (failed_total) fprintf(stderr, "flow eval: %s: %d of %d %s samples gave no surface (scored as the identity)\n", e->label, failed_total, n_idx, sf_flow_data_type_name(t));
                sf_flow_field_free(&fieldm);
            }
            cli_progress_end(&bar, n_idx, sf_flow_data_type_name(t));
            sf_flow_knn_free(&db.knn);
            sf_flow_field_free(&field0);
            free(vox); free(flow); free(tmp); free(moved); free(chw); free(ibatch);
        }
        /* Fig. 6 d, e: mesh inputs, noise and missing parts */
        if (robustness) {
            static const float levels[6] = {0, 10, 20, 30, 40, 50};
            long long seed = dataset_seed(dirs[0].path);
            eval_model *fm = NULL, *smod = NULL;
            knn_db db;
            int s, n_idx = 0, idx[4096], kind, lv;
            float *pts = (float *)malloc(sizeof(float) * 3 * 70000), *vox = (float *)malloc(sizeof(float) * 32768), *chw = (float *)malloc(sizeof(float) * 3 * 32768);
            float *flow = (float *)malloc(sizeof(float) * 3 * 32768), *tmp = (float *)malloc(sizeof(float) * 3 * 32768), *moved = (float *)malloc(sizeof(float) * 3 * 65536);
            sf_flow_field field0, fieldm;
            sf_mesh mesh;
            cli_progress bar;
            memset(&db, 0, sizeof db); memset(&field0, 0, sizeof field0); memset(&fieldm, 0, sizeof fieldm); memset(&mesh, 0, sizeof mesh);
            for (i = 0; i < n_models; i++) {
                if (models[i].m.category != c || models[i].only_type >= 0) continue;
                if (!models[i].synthesis && (!fm || models[i].m.net.arch == SF_FLOW_F2_32)) fm = &models[i];
                if (models[i].synthesis && (!smod || models[i].m.net.arch == SF_FLOW_S2_32)) smod = &models[i];
            }
            if (!pts || !vox || !chw || !flow || !tmp || !moved || seed < 0) { fprintf(stderr, "shapeflow: flow eval: robustness needs %s/dataset.json\n", dirs[0].path); goto done; }
            if (knn && !knn_build(&ctx, &db, &dirs[0].train, SF_FLOW_DATA_MESH, knn_max)) { rc = fail_ctx(&ctx); goto done; }
            for (s = 0; s < dirs[0].test.n; s++) {
                const flow_ref *r = &dirs[0].test.sample[s];
                if (dirs[0].test.shards[r->shard].info[7 * (size_t)r->index + 5] == SF_FLOW_DATA_MESH && n_idx < 4096) idx[n_idx++] = s;
            }
            if (n_idx > robust_samples) { for (s = 0; s < robust_samples; s++) idx[s] = idx[(int64_t)s * n_idx / robust_samples]; n_idx = robust_samples; }
            if (sf_flow_field_alloc(&ctx, &field0, dirs[0].res, &dirs[0].test.cube, dirs[0].test.basis) != SF_OK) { rc = fail_ctx(&ctx); goto done; }
            if (fm && sf_flow_field_alloc(&ctx, &fieldm, fm->m.net.res, &fm->m.cube, fm->m.basis) != SF_OK) { rc = fail_ctx(&ctx); goto done; }
            cli_progress_start(&bar, "flow eval robustness", 2.0 * 6 * n_idx, "inputs");
            for (kind = 0; kind < 2; kind++)
                for (lv = 0; lv < 6; lv++)
                    for (s = 0; s < n_idx; s++) {
                        const flow_ref *r = &dirs[0].test.sample[idx[s]];
                        const sf_flow_shard *sh = &dirs[0].test.shards[r->shard];
                        int64_t e0 = sh->eval_offset[r->index], e1 = sh->eval_offset[r->index + 1];
                        float intent[SF_FLOW_ATTRIBUTES];
                        uint64_t cseed = ((uint64_t)idx[s] << 8) ^ (uint64_t)(kind * 16 + lv);
                        int nq = 0, m;
                        if (!source_mesh(&ctx, (unsigned long long)seed, sh, r->index, &mesh) ||
                            sf_flow_shard_sample(&ctx, sh, r->index, NULL, intent, NULL) != SF_OK) { rc = fail_ctx(&ctx); goto done; }
                        int last_R = 0;
                        for (m = 0; m < 3; m++) {   /* 0 kNN, 1 S2-32, 2 F2-32 */
                            eval_model *e = m == 1 ? smod : m == 2 ? fm : NULL;
                            int R = e ? e->m.net.res : dirs[0].res, dd = e ? e->dir : 0;
                            const sf_flow_shard *shm = &dirs[dd].test.shards[dirs[dd].test.sample[idx[s]].shard];
                            int qm = dirs[dd].test.sample[idx[s]].index;
                            int64_t f0 = shm->eval_offset[qm], f1 = shm->eval_offset[qm + 1];
                            double err = -1;
                            if ((m == 0 && !knn) || (m > 0 && !e)) continue;
                            /* one corrupted input a resolution (same seed: the same holes or noise for every method) */
                            if (R != last_R && !corrupt_input(&ctx, &mesh, shm->eval_src + 3 * f0, (int)(f1 - f0), R, &shm->cube, kind, levels[lv], cseed, vox, pts, &nq, 70000)) { rc = fail_ctx(&ctx); goto done; }
                            last_R = R;
                            if (m == 0) {
                                sf_flow_knn_result kr;
                                if (nq == 0) err = flow_point_error(&ctx, sh, r->index, &field0, NULL, moved);
                                else {
                                    if (sf_flow_knn_query(&ctx, &db.knn, pts, nq, intent, k_main, &kr) != SF_OK || !knn_blend(&ctx, &dirs[0].train, &kr, k_main, flow, tmp)) { rc = fail_ctx(&ctx); goto done; }
                                    err = flow_point_error(&ctx, sh, r->index, &field0, flow, moved);
                                }
                            } else {
                                if (sf_flow_model_predict(&ctx, &e->m, vox, intent, 1, chw) != SF_OK) { rc = fail_ctx(&ctx); goto done; }
                                if (m == 1) {
                                    int failed;
                                    err = synthesis_error(&ctx, chw, R, &shm->cube, shm->eval_dst + 3 * f0, (int)(f1 - f0), &failed);
                                    if (failed) err = flow_point_error(&ctx, shm, qm, &fieldm, NULL, moved);
                                } else err = flow_point_error(&ctx, shm, qm, &fieldm, chw, moved);
                            }
                            (void)e0; (void)e1;
                            robust[kind][lv][m] += err;
                            robust_n[kind][lv][m] += 1;
                        }
                        cli_progress_update(&bar, (double)((kind * 6 + lv) * n_idx + s + 1), kind ? "missing" : "noise");
                    }
            cli_progress_end(&bar, 2.0 * 6 * n_idx, "robustness");
            for (kind = 0; kind < 2; kind++) {
                static const char *names[3] = {"kNN", "S2-32", "F2-32"};
                double xs[6], ys[3][6];
                sf_plot_series ser[3];
                sf_plot plot;
                int ns = 0, mm;
                char title[96];
                snprintf(path, sizeof path, "%s/robust_%s.csv", out, kind ? "missing" : "noise");
                if (!(f = fopen(path, "w"))) { fprintf(stderr, "shapeflow: cannot write %s\n", path); goto done; }
                fprintf(f, "percent");
                for (mm = 0; mm < 3; mm++) if (robust_n[kind][0][mm] > 0) fprintf(f, ",%s", mm == 0 ? "kNN" : mm == 1 ? smod->label : fm->label);
                fprintf(f, "\n");
                for (lv = 0; lv < 6; lv++) {
                    xs[lv] = levels[lv];
                    fprintf(f, "%g", (double)levels[lv]);
                    for (mm = 0; mm < 3; mm++) if (robust_n[kind][0][mm] > 0) { ys[mm][lv] = robust[kind][lv][mm] / robust_n[kind][lv][mm]; fprintf(f, ",%.4f", ys[mm][lv]); }
                    fprintf(f, "\n");
                }
                fclose(f);
                memset(&plot, 0, sizeof plot);
                for (mm = 0; mm < 3; mm++) if (robust_n[kind][0][mm] > 0) {
                    memset(&ser[ns], 0, sizeof ser[ns]);
                    ser[ns].name = mm == 0 ? names[0] : mm == 1 ? smod->label : fm->label;
                    ser[ns].x = xs; ser[ns].y = ys[mm]; ser[ns].n = 6;
                    ns++;
                }
                snprintf(title, sizeof title, "%s, mesh inputs: %s", cname, kind ? "missing parts" : "noise");
                plot.title = title;
                plot.xlabel = kind ? "missing (% of filled voxels)" : "noise (% of filled voxels added)";
                plot.ylabel = "error (cube edge x 10^-2)";
                plot.series = ser; plot.n_series = ns;
                snprintf(path, sizeof path, "%s/robust_%s.svg", out, kind ? "missing" : "noise");
                if (sf_svg_plot(&ctx, path, &plot) != SF_OK) { rc = fail_ctx(&ctx); goto done; }
            }
            sf_flow_knn_free(&db.knn);
            sf_flow_field_free(&field0); sf_flow_field_free(&fieldm);
            sf_mesh_free(&mesh);
            free(pts); free(vox); free(chw); free(flow); free(tmp); free(moved);
        }
        /* Fig. 5: one test shape, its three input types, steps 0..3 */
        if (fig5) {
            eval_model *fm = NULL;
            long long seed = dataset_seed(dirs[0].path);
            sf_image rows[3];
            int typ, have = 0, pick_shape = -1, pick_attr = 2, pick_level = 1;
            memset(rows, 0, sizeof rows);
            for (i = 0; i < n_models; i++)
                if (models[i].m.category == c && !models[i].synthesis && models[i].only_type < 0 &&
                    (!fm || models[i].m.net.arch == SF_FLOW_F2_32 || (fm->m.net.arch != SF_FLOW_F2_32 && models[i].m.net.res > fm->m.net.res))) fm = &models[i];
            if (fm && seed >= 0) {
                const flow_set *ts = &dirs[fm->dir].test;
                for (typ = 0; typ < 3; typ++) {
                    sf_mesh in, panels[4];
                    const sf_mesh *pp[4];
                    sf_render_options ro;
                    int s, q = -1, st;
                    const sf_flow_shard *sh = NULL;
                    memset(&in, 0, sizeof in); memset(panels, 0, sizeof panels);
                    /* the "more" step of the chosen attribute from a low level, on the first test shape */
                    for (s = 0; s < ts->n && q < 0; s++) {
                        const sf_flow_shard *x = &ts->shards[ts->sample[s].shard];
                        const int32_t *inf = x->info + 7 * (size_t)ts->sample[s].index;
                        if (pick_shape < 0 && inf[5] == typ) pick_shape = inf[1];
                        if (inf[1] == pick_shape && inf[2] == pick_attr && inf[3] == pick_level && inf[4] > 0 && inf[5] == typ) { q = ts->sample[s].index; sh = x; }
                    }
                    if (q < 0) continue;
                    if (typ == SF_FLOW_DATA_MESH) { if (!source_mesh(&ctx, (unsigned long long)seed, sh, q, &in)) { rc = fail_ctx(&ctx); goto done; } }
                    else {
                        int64_t e0 = sh->eval_offset[q], e1 = sh->eval_offset[q + 1];
                        if (sf_mesh_alloc(&ctx, &in, (int)(e1 - e0), 0, 0, 0) != SF_OK) { rc = fail_ctx(&ctx); goto done; }
                        memcpy(in.positions, sh->eval_src + 3 * e0, sizeof(float) * 3 * (size_t)(e1 - e0));
                    }
                    for (st = 0; st < 4; st++) {
                        sf_flow_deform_options o;
                        if (sf_mesh_copy(&ctx, st == 0 ? &in : &panels[st - 1], &panels[st]) != SF_OK) { rc = fail_ctx(&ctx); goto done; }
                        if (st == 0) continue;
                        memset(&o, 0, sizeof o);
                        if (sf_flow_intention_parse(&ctx, c, sf_shape_attribute_name(c, pick_attr), o.intention) != SF_OK) { rc = fail_ctx(&ctx); goto done; }
                        o.as_points = typ != SF_FLOW_DATA_MESH;
                        if (sf_flow_deform(&ctx, &fm->m, &panels[st], &o, NULL) != SF_OK) { rc = fail_ctx(&ctx); goto done; }
                    }
                    for (st = 0; st < 4; st++) pp[st] = &panels[st];
                    memset(&ro, 0, sizeof ro);
                    ro.width = 300; ro.height = 260;
                    ro.frame = &fm->m.cube;
                    ro.azimuth = 35; ro.elevation = 20;
                    if (sf_render_panels(&ctx, pp, 4, &ro, &rows[have]) != SF_OK) { rc = fail_ctx(&ctx); goto done; }
                    {
                        static const unsigned char ink[3] = {40, 40, 40};
                        char label[64];
                        for (st = 0; st < 4; st++) {
                            snprintf(label, sizeof label, "%s, step %d", sf_flow_data_type_name(typ), st);
                            sf_image_text(&rows[have], 300 * st + 6, 6, 2, label, ink);
                        }
                    }
                    have++;
                    sf_mesh_free(&in);
                    for (st = 0; st < 4; st++) sf_mesh_free(&panels[st]);
                }
                if (have) {
                    sf_image grid;
                    memset(&grid, 0, sizeof grid);
                    if (!cli_stack_images(&ctx, rows, have, &grid)) { rc = fail_ctx(&ctx); goto done; }
                    snprintf(path, sizeof path, "%s/fig5_%s.png", out, cname);
                    if (sf_image_save_png(&ctx, path, &grid) != SF_OK) { rc = fail_ctx(&ctx); sf_image_free(&grid); goto done; }
                    fprintf(stderr, "flow eval: %s (%s, %s+ from level %d, steps 0..3)\n", path, fm->label, sf_shape_attribute_name(c, pick_attr), pick_level);
                    sf_image_free(&grid);
                }
                for (typ = 0; typ < have; typ++) sf_image_free(&rows[typ]);
            }
        }
        for (j = 0; j < n_dirs; j++) { flow_set_free(&dirs[j].test); flow_set_free(&dirs[j].train); }
    }
    /* the tables, the sweep, the query times */
    for (i = 0; i < SF_FLOW_DATA_TYPE_COUNT; i++)
        if (tables[i].n_rows && !table_write(&tables[i], out, sf_flow_data_type_name(i))) goto done;
    if (knn) {
        int t, kk;
        snprintf(path, sizeof path, "%s/knn_sweep.csv", out);
        if (!(f = fopen(path, "w"))) { fprintf(stderr, "shapeflow: cannot write %s\n", path); goto done; }
        fprintf(f, "k");
        for (t = 0; t < SF_FLOW_DATA_TYPE_COUNT; t++) if (sweep_n[t] > 0) fprintf(f, ",%s", sf_flow_data_type_name(t));
        fprintf(f, "\n");
        for (kk = 3; kk <= EVAL_MAX_K; kk += 2) {
            fprintf(f, "%d", kk);
            for (t = 0; t < SF_FLOW_DATA_TYPE_COUNT; t++) if (sweep_n[t] > 0) fprintf(f, ",%.4f", sweep_sum[t][kk] / sweep_n[t]);
            fprintf(f, "\n");
        }
        fclose(f);
        snprintf(path, sizeof path, "%s/knn.json", out);
        if (!(f = fopen(path, "w"))) { fprintf(stderr, "shapeflow: cannot write %s\n", path); goto done; }
        fprintf(f, "{\"k\":%d,\"queries\":%.0f,\"mean_query_ms\":%.3f,\"max_query_ms\":%.3f,\"mean_entries\":%.0f,\"max_entries\":%lld,"
                   "\"mean_same_intention\":%.1f,\"mean_abandoned\":%.1f}\n", k_main, n_queries, n_queries ? 1e3 * query_s / n_queries : 0,
                1e3 * query_max, n_queries ? entries_sum / n_queries : 0, db_entries_max, n_queries ? visited_sum / n_queries : 0,
                n_queries ? abandoned_sum / n_queries : 0);
        fclose(f);
        fprintf(stderr, "flow eval: kNN: %.0f queries, %.2f ms a query on average (max %.2f) against %.0f entries (%.0f of the same intention, %.0f of them cut short)\n",
                n_queries, n_queries ? 1e3 * query_s / n_queries : 0, 1e3 * query_max, n_queries ? entries_sum / n_queries : 0,
                n_queries ? visited_sum / n_queries : 0, n_queries ? abandoned_sum / n_queries : 0);
    }
    fprintf(stderr, "flow eval: tables in %s\n", out);
    rc = EXIT_OK;
done:
    for (i = 0; i < n_models; i++) sf_flow_model_free(&models[i].m);
    for (j = 0; j < n_dirs; j++) { flow_set_free(&dirs[j].test); flow_set_free(&dirs[j].train); }
    sf_context_release(&ctx);
    if (pool) sf_thread_pool_destroy(pool);
    return rc;
}
