/* shapeflow match: the matching data (procedural articulated bodies, real meshes bent at a joint),
   the rulers (geodesic, cycle and PCK errors) and the classical baselines (rigid, WKS, ZoomOut). */
#define _POSIX_C_SOURCE 200809L
#define SF_THREADS   /* the pool's declarations (its code: the implementation, tools/shapeflow.c or build/obj/shapeflow.o) */
#include "cli.h"
#include <math.h>
#include <stdlib.h>
#include <string.h>
#include <sys/stat.h>
#include <sys/types.h>
#include <unistd.h>

static const char *match_help =
    "usage: shapeflow match X Y [--method net|rigid|wks|zoomout] [--model M] [--finetune 50] [--no-race]\n"
    "                            [--readout association|deformation] -o CORR.txt [--reverse CORR_YX.txt]\n"
    "                            [--png TRANSFER.png] [--ply-colors PREFIX] [--json] [--clean]\n"
    "                            [--largest-component] [--threads T]\n"
    "       shapeflow match train --data DIR[,DIR...] ... -o MODEL.safetensors   (see match train --help)\n"
    "       shapeflow match data --class human|animal --pairs N [--verts 5000] [--topo] [--partial] [--rotate]\n"
    "                            [--noise S] [--density D] [--split train|val|test] [--same-identity] [--seed S]\n"
    "                            [--preview] [--format ply|off] -o DIR\n"
    "       shapeflow match real MESH [MESH ...] [--pairs-per-mesh 2] [--verts 5000] [--seed S] [--preview] -o DIR\n"
    "       shapeflow match eval X Y CORR.txt GT.txt [--reverse CORR_YX.txt] [--y-geodesic MESH] [--json] [--svg PCK.svg]\n"
    "       shapeflow match eval --dir DIR [--methods rigid,wks,zoomout,net] [--model M] [--finetune 50] [--net-name net]\n"
    "                            [--readout association|deformation] [--md TABLE.md] [--svg PCK.svg] [--json]\n"
    "       shapeflow match eigs MESH [--k 50] [--json]\n"
    "\n"
    "Dense correspondence between two shapes, and the data and rulers to judge it.\n"
    "  match X Y        a correspondence X -> Y (one Y vertex a line). net (default): the deformation-guided\n"
    "                   networks of the model (default: the shipped tools/models/match.safetensors) after\n"
    "                   a rigid pre-alignment, fine-tuned on the pair for --finetune epochs (0: none), read\n"
    "                   from the finest association or the deformed X's nearest Y vertex (--readout).\n"
    "                   The pre-alignment tries every class and sign choice and keeps the networks' lowest\n"
    "                   loss; when the runner-up orientation of X is close (within 1.5x), both are\n"
    "                   fine-tuned for 30% of the epochs and the lower loss goes on (--no-race: never).\n"
    "                   Classical: rigid (PCA axes + trimmed ICP + nearest vertex), wks (wave kernel\n"
    "                   signatures), zoomout (WKS refined by ZoomOut). --png draws X colored by position\n"
    "                   beside Y colored through the map; --ply-colors writes both as colored PLYs.\n"
    "                   Bad inputs are refused with the reason; the repairs are options: --clean drops\n"
    "                   degenerate faces and unreferenced vertices, --largest-component keeps the\n"
    "                   largest piece. Indices stay the files' own; a dropped vertex maps to -1.\n"
    "  match data       pairs of generated bodies with exact ground truth: two identities and poses of a\n"
    "                   split, each remeshed on its own. --topo glues parts of Y that nearly touch,\n"
    "                   --partial makes Y a single-view range mesh, --rotate moves Y rigidly, --noise\n"
    "                   jitters Y (S mean edges). Writes DIR/pair_NNNN/{x,y}.ply, gt.txt (X -> Y, -1:\n"
    "                   none), gt_yx.txt, y_clean.ply (topo: Y before gluing), preview.png, and\n"
    "                   DIR/manifest.json with the pairs, the shared-vertex count of two remeshings of\n"
    "                   one shape, and the geodesic shortcuts of the topo pairs.\n"
    "  match real       pairs from real meshes: a limb found on the mesh (a geodesic extremity and its\n"
    "                   narrowest cross-section) bent by a smooth rotation, X and Y remeshed on their own.\n"
    "  match eval       mean geodesic error / sqrt(area Y), / diameter, PCK curve and AUC, cycle error;\n"
    "                   --dir scores every pair of a directory for each method (running the classical\n"
    "                   ones where corr_METHOD.txt is missing) and writes a Markdown table and PCK curves.\n"
    "  match eigs       the first k cotangent-Laplacian eigenvalues (shift-invert Lanczos) and the time.\n";

static int parse_split(const char *s)
{
    if (strcmp(s, "train") == 0) return SF_FLOW_SPLIT_TRAIN;
    if (strcmp(s, "val") == 0) return SF_FLOW_SPLIT_VAL;
    if (strcmp(s, "test") == 0) return SF_FLOW_SPLIT_TEST;
    return -1;
}

static int make_dir(const char *path)
{
    struct stat st;
    if (stat(path, &st) == 0) return S_ISDIR(st.st_mode) ? 0 : -1;
    return mkdir(path, 0777);
}

int match_file_exists(const char *path)
{
    struct stat st;
    return stat(path, &st) == 0;
}

sf_thread_pool *match_attach_threads(sf_context *ctx, int threads)
{
    sf_thread_pool *pool = NULL;
    if (threads <= 0) threads = 2;
    if (threads > 1) { pool = sf_thread_pool_create(threads); sf_context_set_thread_pool(ctx, pool); }
    return pool;
}

int match_load_mesh(sf_context *ctx, const char *path, sf_mesh *m)
{
    memset(m, 0, sizeof *m);
    if (sf_mesh_load(ctx, path, NULL, m, NULL) != SF_OK) return 0;
    if (!m->normals && sf_mesh_compute_normals(ctx, m) != SF_OK) return 0;
    return 1;
}

/* X colored by its positions, Y by the colors of its true partners (gray where none), side by side,
   each framed on its own (a rotated Y sits elsewhere). */
static int write_preview(sf_context *ctx, const char *path, sf_mesh *x, sf_mesh *y, const int32_t *gt_yx)
{
    sf_render_options ro;
    sf_image a, b, out;
    int v, row, ok = 0;
    memset(&ro, 0, sizeof ro);
    memset(&a, 0, sizeof a); memset(&b, 0, sizeof b); memset(&out, 0, sizeof out);
    ro.width = 420; ro.height = 480; ro.azimuth = 20; ro.elevation = 12;
    if (sf_mesh_color_by_xyz(ctx, x, NULL) != SF_OK) return 0;
    if (!y->colors) { y->colors = (unsigned char *)calloc((size_t)y->n_vertices, 4); if (!y->colors) return 0; }
    for (v = 0; v < y->n_vertices; v++) {
        int s = gt_yx[v], k;
        for (k = 0; k < 3; k++) y->colors[4 * v + k] = s >= 0 ? x->colors[4 * s + k] : 150;
        y->colors[4 * v + 3] = 255;
    }
    if (sf_render(ctx, x, &ro, &a) != SF_OK || sf_render(ctx, y, &ro, &b) != SF_OK) goto done;
    if (sf_image_alloc(ctx, &out, a.width + b.width, a.height, 3) != SF_OK) goto done;
    for (row = 0; row < a.height; row++) {
        memcpy(out.pixels + (size_t)row * out.width * 3, a.pixels + (size_t)row * a.width * 3, (size_t)a.width * 3);
        memcpy(out.pixels + ((size_t)row * out.width + a.width) * 3, b.pixels + (size_t)row * b.width * 3, (size_t)b.width * 3);
    }
    ok = sf_image_save_png(ctx, path, &out) == SF_OK;
done:
    sf_image_free(&a); sf_image_free(&b); sf_image_free(&out);
    return ok;
}

static int save_locs(const char *path, const sf_surface_locs *l)
{
    char tmp[1100];
    FILE *f;
    int i;
    snprintf(tmp, sizeof tmp, "%s.tmp", path);
    f = fopen(tmp, "w");
    if (!f) return 0;
    fprintf(f, "# template face, barycentric coordinates (one line a vertex)\n");
    for (i = 0; i < l->n; i++) fprintf(f, "%d %.7g %.7g %.7g\n", l->face[i], l->bary[3 * i], l->bary[3 * i + 1], l->bary[3 * i + 2]);
    if (fclose(f) != 0) return 0;
    return rename(tmp, path) == 0;
}

/* relative shortening of geodesics by the gluing, over n random vertex pairs */
static int topo_shortcuts(sf_context *ctx, const sf_mesh *clean, const sf_mesh *glued, int n, uint64_t seed, double *mean_rel,
                          double *frac10, double *max_rel)
{
    int32_t *a = (int32_t *)malloc(sizeof(int32_t) * (size_t)n), *b = (int32_t *)malloc(sizeof(int32_t) * (size_t)n);
    double *d0 = (double *)malloc(sizeof(double) * (size_t)n), *d1 = (double *)malloc(sizeof(double) * (size_t)n);
    sf_rng rng;
    int i, ok = 0, cnt = 0;
    *mean_rel = *frac10 = *max_rel = 0;
    if (!a || !b || !d0 || !d1) goto done;
    sf_rng_seed(&rng, seed, 77);
    for (i = 0; i < n; i++) { a[i] = (int32_t)sf_rng_below(&rng, (uint32_t)clean->n_vertices); b[i] = (int32_t)sf_rng_below(&rng, (uint32_t)clean->n_vertices); }
    if (sf_mesh_geodesic_pairs(ctx, clean, a, b, n, d0) != SF_OK || sf_mesh_geodesic_pairs(ctx, glued, a, b, n, d1) != SF_OK) goto done;
    for (i = 0; i < n; i++) {
        double rel;
        if (!(d0[i] > 0 && d0[i] < INFINITY)) continue;
        rel = (d0[i] - d1[i]) / d0[i];
        *mean_rel += rel;
        if (rel > 0.1) *frac10 += 1;
        if (rel > *max_rel) *max_rel = rel;
        cnt++;
    }
    if (cnt) { *mean_rel /= cnt; *frac10 /= cnt; }
    ok = 1;
done:
    free(a); free(b); free(d0); free(d1);
    return ok;
}

/* how many vertices of two remeshings (other seeds) of one shape coincide within tol */
static int shared_vertices(sf_context *ctx, const sf_body_template *t, const sf_body_identity *id, int verts, uint64_t seed,
                           int *n_a, int *shared)
{
    sf_mesh rest, m[2];
    sf_surface_locs l[2];
    sf_kdtree tree;
    int k, v, ok = 0;
    memset(&rest, 0, sizeof rest); memset(m, 0, sizeof m); memset(l, 0, sizeof l); memset(&tree, 0, sizeof tree);
    *shared = 0;
    if (sf_body_build(ctx, t, id, NULL, &rest) != SF_OK) return 0;
    for (k = 0; k < 2; k++) {
        sf_remesh_options ro;
        memset(&ro, 0, sizeof ro);
        ro.target_vertices = verts;
        ro.seed = seed * 2 + (uint64_t)k + 1;
        if (sf_mesh_remesh(ctx, &rest, &ro, &m[k], &l[k], NULL) != SF_OK) goto done;
    }
    if (sf_kdtree_build(ctx, m[1].positions, m[1].n_vertices, &tree) != SF_OK) goto done;
    for (v = 0; v < m[0].n_vertices; v++) {
        float d2;
        sf_kdtree_nearest(&tree, m[0].positions + 3 * (size_t)v, &d2);
        if (d2 <= 1e-12f) (*shared)++;   /* within 1 micrometer */
    }
    *n_a = m[0].n_vertices;
    ok = 1;
done:
    sf_mesh_free(&rest);
    for (k = 0; k < 2; k++) { sf_mesh_free(&m[k]); sf_surface_locs_free(&l[k]); }
    sf_kdtree_free(&tree);
    return ok;
}

static int cmd_match_data(int argc, char **argv)
{
    const char *out_dir = NULL, *cls_name = NULL, *fmt = "ply";
    int pairs = 0, verts = 5000, topo = 0, partial = 0, rotate = 0, split = SF_FLOW_SPLIT_TEST, same = 0, preview = 0, threads = 2, i;
    double noise = 0, density = 0;
    uint64_t seed = 1;
    sf_context ctx;
    sf_thread_pool *pool;
    sf_body_template tmpl;
    FILE *man = NULL;
    char path[1200], tmp[1300];
    cli_progress prog;
    double sum_rel = 0, sum_f10 = 0, max_rel = 0, t_start = now_seconds();
    int n_topo = 0, total_bridges = 0, rc = EXIT_FAILED, cls, shared_n = 0, shared_k = 0;
    for (i = 2; i < argc; i++) {
        if (is_help(argv[i])) { fputs(match_help, stdout); return EXIT_OK; }
        else if (strcmp(argv[i], "--class") == 0 && i + 1 < argc) cls_name = argv[++i];
        else if (strcmp(argv[i], "--pairs") == 0 && i + 1 < argc) { if ((pairs = parse_count(argv[++i])) < 1) return usage_error("match data: --pairs wants a positive count, not '%s'", argv[i]); }
        else if (strcmp(argv[i], "--verts") == 0 && i + 1 < argc) { verts = parse_count(argv[++i]); if (verts < 1000 || verts > 15000) return usage_error("match data: --verts must be in [1000, 15000], not '%s'", argv[i]); }
        else if (strcmp(argv[i], "--topo") == 0) topo = 1;
        else if (strcmp(argv[i], "--partial") == 0) partial = 1;
        else if (strcmp(argv[i], "--rotate") == 0) rotate = 1;
        else if (strcmp(argv[i], "--same-identity") == 0) same = 1;
        else if (strcmp(argv[i], "--preview") == 0) preview = 1;
        else if (strcmp(argv[i], "--noise") == 0 && i + 1 < argc) { noise = atof(argv[++i]); if (!(noise >= 0 && noise <= 2)) return usage_error("match data: --noise must be in [0, 2] mean edges, not '%s'", argv[i]); }
        else if (strcmp(argv[i], "--density") == 0 && i + 1 < argc) { density = atof(argv[++i]); if (!(density >= 0 && density <= 3)) return usage_error("match data: --density must be in [0, 3], not '%s'", argv[i]); }
        else if (strcmp(argv[i], "--split") == 0 && i + 1 < argc) { if ((split = parse_split(argv[++i])) < 0) return usage_error("match data: --split is train, val or test, not '%s'", argv[i]); }
        else if (strcmp(argv[i], "--seed") == 0 && i + 1 < argc) seed = strtoull(argv[++i], NULL, 10);
        else if (strcmp(argv[i], "--threads") == 0 && i + 1 < argc) threads = atoi(argv[++i]);
        else if (strcmp(argv[i], "--format") == 0 && i + 1 < argc) { fmt = argv[++i]; if (strcmp(fmt, "ply") && strcmp(fmt, "off")) return usage_error("match data: --format is ply or off, not '%s'", fmt); }
        else if (strcmp(argv[i], "-o") == 0 && i + 1 < argc) out_dir = argv[++i];
        else return usage_error("match data: unknown option '%s'", argv[i]);
    }
    if (!cls_name || (cls = sf_body_class_from_name(cls_name)) < 0) return usage_error("match data: --class human|animal is required%s", "");
    if (!pairs) return usage_error("match data: --pairs N is required%s", "");
    if (!out_dir) return usage_error("match data: -o DIR is required%s", "");
    if (topo && partial) return usage_error("match data: --topo and --partial do not combine (a range mesh has no contacts to glue)%s", "");
    if (make_dir(out_dir) != 0) { fprintf(stderr, "shapeflow: match data: cannot create directory %s\n", out_dir); return EXIT_FAILED; }
    memset(&ctx, 0, sizeof ctx);
    pool = match_attach_threads(&ctx, threads);
    memset(&tmpl, 0, sizeof tmpl);
    fprintf(stderr, "shapeflow: building the %s template...\n", cls_name);
    if (sf_body_template_build(&ctx, cls, NULL, &tmpl) != SF_OK) { fail_ctx(&ctx); goto out; }
    snprintf(path, sizeof path, "%s/manifest.json", out_dir);
    snprintf(tmp, sizeof tmp, "%s.tmp", path);
    man = fopen(tmp, "w");
    if (!man) { fprintf(stderr, "shapeflow: match data: cannot write %s\n", tmp); goto out; }
    fprintf(man, "{\"format\":\"shapeflow-match-pairs/1\",\"class\":\"%s\",\"split\":\"%s\",\"seed\":%llu,\"verts\":%d,"
                 "\"topo\":%d,\"partial\":%d,\"rotate\":%d,\"noise\":%g,\"density\":%g,\"same_identity\":%d,"
                 "\"template_vertices\":%d,\"mesh_format\":\"%s\",\"pairs\":[",
            cls_name, sf_flow_split_name(split), (unsigned long long)seed, verts, topo, partial, rotate, noise, density, same,
            tmpl.mesh.n_vertices, fmt);
    cli_progress_start(&prog, "match data", pairs, "pairs");
    for (i = 0; i < pairs; i++) {
        sf_match_pair_options po;
        sf_match_pair P;
        char dir[1100], f[1200];
        double t0 = now_seconds(), rel = 0, f10 = 0, mx = 0;
        int none = 0, v, k;
        memset(&po, 0, sizeof po);
        po.n_vertices = verts; po.split = split; po.seed = seed; po.topo = topo; po.partial = partial;
        po.noise = (float)noise; po.rotate = rotate; po.density_variation = (float)density; po.same_identity = same;
        if (sf_match_pair_generate(&ctx, &tmpl, &po, i, &P) != SF_OK) { fail_ctx(&ctx); goto out; }
        snprintf(dir, sizeof dir, "%s/pair_%04d", out_dir, i);
        if (make_dir(dir) != 0) { fprintf(stderr, "shapeflow: match data: cannot create %s\n", dir); sf_match_pair_free(&P); goto out; }
        snprintf(f, sizeof f, "%s/x.%s", dir, fmt);
        if (sf_mesh_save(&ctx, f, &P.x, NULL) != SF_OK) { fail_ctx(&ctx); sf_match_pair_free(&P); goto out; }
        snprintf(f, sizeof f, "%s/y.%s", dir, fmt);
        if (sf_mesh_save(&ctx, f, &P.y, NULL) != SF_OK) { fail_ctx(&ctx); sf_match_pair_free(&P); goto out; }
        if (topo) {
            snprintf(f, sizeof f, "%s/y_clean.%s", dir, fmt);
            if (sf_mesh_save(&ctx, f, &P.y_clean, NULL) != SF_OK) { fail_ctx(&ctx); sf_match_pair_free(&P); goto out; }
            topo_shortcuts(&ctx, &P.y_clean, &P.y, 2000, seed + (uint64_t)i, &rel, &f10, &mx);
            sum_rel += rel; sum_f10 += f10; if (mx > max_rel) max_rel = mx;
            n_topo++; total_bridges += P.bridges;
        }
        snprintf(f, sizeof f, "%s/gt.txt", dir);
        if (sf_correspondence_save(&ctx, f, P.gt_xy, P.x.n_vertices) != SF_OK) { fail_ctx(&ctx); sf_match_pair_free(&P); goto out; }
        snprintf(f, sizeof f, "%s/gt_yx.txt", dir);
        if (sf_correspondence_save(&ctx, f, P.gt_yx, P.y.n_vertices) != SF_OK) { fail_ctx(&ctx); sf_match_pair_free(&P); goto out; }
        snprintf(f, sizeof f, "%s/x_template.txt", dir);
        if (!save_locs(f, &P.x_locs)) { fprintf(stderr, "shapeflow: cannot write %s\n", f); sf_match_pair_free(&P); goto out; }
        snprintf(f, sizeof f, "%s/y_template.txt", dir);
        if (!save_locs(f, &P.y_locs)) { fprintf(stderr, "shapeflow: cannot write %s\n", f); sf_match_pair_free(&P); goto out; }
        if (preview) {
            snprintf(f, sizeof f, "%s/preview.png", dir);
            if (!write_preview(&ctx, f, &P.x, &P.y, P.gt_yx)) { fail_ctx(&ctx); sf_match_pair_free(&P); goto out; }
        }
        for (v = 0; v < P.x.n_vertices; v++) none += P.gt_xy[v] < 0;
        fprintf(man, "%s\n{\"dir\":\"pair_%04d\",\"identity\":[%d,%d],\"pose\":[%d,%d],\"x_vertices\":%d,\"y_vertices\":%d,"
                     "\"gt_none\":%d,\"bridges\":%d,\"pose_attempts\":%d,\"rotation\":[",
                i ? "," : "", i, P.identity[0], P.identity[1], P.pose[0], P.pose[1], P.x.n_vertices, P.y.n_vertices, none,
                P.bridges, P.pose_attempts);
        for (k = 0; k < 9; k++) fprintf(man, "%s%.7g", k ? "," : "", P.rotation[k]);
        fprintf(man, "],\"translation\":[%.7g,%.7g,%.7g]", P.translation[0], P.translation[1], P.translation[2]);
        if (topo) fprintf(man, ",\"y_clean\":\"y_clean.%s\",\"shortcut_mean\":%.5f,\"shortcut_over_10pct\":%.5f,\"shortcut_max\":%.5f", fmt, rel, f10, mx);
        fprintf(man, ",\"seconds\":%.3f}", now_seconds() - t0);
        if (i == 0 && !partial) {   /* two more remeshings of X's rest shape: how many vertices coincide */
            if (shared_vertices(&ctx, &tmpl, &P.identity_params[0], verts, seed, &shared_n, &shared_k))
                fprintf(stderr, "shapeflow: two remeshings of one shape share %d of %d vertices\n", shared_k, shared_n);
        }
        sf_match_pair_free(&P);
        cli_progress_update(&prog, i + 1, NULL);
    }
    fprintf(man, "]");
    if (shared_n) fprintf(man, ",\"shared_vertices\":{\"vertices\":%d,\"shared\":%d,\"tolerance_m\":1e-6}", shared_n, shared_k);
    if (n_topo) fprintf(man, ",\"topo_summary\":{\"pairs\":%d,\"bridges\":%d,\"shortcut_mean\":%.5f,\"shortcut_over_10pct\":%.5f,\"shortcut_max\":%.5f}",
                        n_topo, total_bridges, sum_rel / n_topo, sum_f10 / n_topo, max_rel);
    fprintf(man, ",\"seconds\":%.2f}\n", now_seconds() - t_start);
    cli_progress_end(&prog, pairs, NULL);
    if (fclose(man) != 0 || rename(tmp, path) != 0) { man = NULL; fprintf(stderr, "shapeflow: match data: cannot write %s\n", path); goto out; }
    man = NULL;
    if (n_topo)
        printf("%d topo pairs, %d bridges: geodesics shorter by %.1f%% on average, %.1f%% of them by more than 10%%, at most %.1f%%\n",
               n_topo, total_bridges, 100 * sum_rel / n_topo, 100 * sum_f10 / n_topo, 100 * max_rel);
    printf("%d pairs in %s (%.1f s)\n", pairs, out_dir, now_seconds() - t_start);
    rc = EXIT_OK;
out:
    if (man) fclose(man);
    sf_body_template_free(&tmpl);
    sf_thread_pool_destroy(pool);
    sf_context_release(&ctx);
    return rc;
}

/* one classical method: the correspondence X -> Y */
static int run_method(sf_context *ctx, const char *method, const sf_mesh *x, const sf_mesh *y, int32_t *corr)
{
    if (strcmp(method, "rigid") == 0) {
        sf_rigid_result rr;
        return sf_match_rigid(ctx, x, y, NULL, &rr, corr) == SF_OK;
    }
    if (strcmp(method, "wks") == 0 || strcmp(method, "zoomout") == 0) {
        sf_spectral_options so;
        memset(&so, 0, sizeof so);
        so.zoomout = strcmp(method, "zoomout") == 0;
        return sf_match_spectral(ctx, x, y, &so, corr) == SF_OK;
    }
    sf_error(ctx, SF_ERR_INVALID, "unknown method '%s' (have rigid, wks, zoomout)", method);
    return 0;
}

/* The documented repairs, asked for by option: cleaning (degenerate faces, unreferenced vertices)
   and keeping the largest connected piece. keep (old vertex count) gets each original vertex's
   index in the repaired mesh, or -1. */
static int repair_mesh(sf_context *ctx, sf_mesh *m, int clean, int largest, int32_t **keep_out, const char *name)
{
    int n0 = m->n_vertices, v;
    int32_t *keep = (int32_t *)malloc(sizeof(int32_t) * (size_t)(n0 ? n0 : 1));
    if (!keep) return 0;
    for (v = 0; v < n0; v++) keep[v] = v;
    if (clean) {
        sf_mesh_clean_report rep;
        int32_t *map = (int32_t *)malloc(sizeof(int32_t) * (size_t)(n0 ? n0 : 1));
        if (!map || sf_mesh_clean(ctx, m, 0, map, &rep) != SF_OK) { free(map); free(keep); return 0; }
        for (v = 0; v < n0; v++) keep[v] = map[v];
        fprintf(stderr, "shapeflow: %s cleaned: %d degenerate faces and %d unreferenced vertices dropped\n", name,
                rep.faces_repeated_vertex + rep.faces_zero_area + rep.faces_out_of_range, rep.vertices_unreferenced);
        free(map);
    }
    if (largest && m->n_faces > 0) {
        sf_graph g;
        int32_t *comp = (int32_t *)malloc(sizeof(int32_t) * (size_t)m->n_vertices), *newid = (int32_t *)malloc(sizeof(int32_t) * (size_t)m->n_vertices);
        int nc = 0, best = 0, *size = NULL, f, nv = 0, nf = 0;
        memset(&g, 0, sizeof g);
        if (!comp || !newid || sf_mesh_graph(ctx, m, &g) != SF_OK || sf_graph_components(ctx, &g, comp, &nc) != SF_OK) { free(comp); free(newid); free(keep); sf_graph_free(&g); return 0; }
        sf_graph_free(&g);
        size = (int *)calloc((size_t)nc, sizeof(int));
        if (!size) { free(comp); free(newid); free(keep); return 0; }
        for (v = 0; v < m->n_vertices; v++) size[comp[v]]++;
        for (v = 1; v < nc; v++) if (size[v] > size[best]) best = v;
        for (v = 0; v < m->n_vertices; v++) newid[v] = comp[v] == best ? nv++ : -1;
        for (f = 0; f < m->n_faces; f++)
            if (newid[m->faces[3 * f]] >= 0) { int k; for (k = 0; k < 3; k++) m->faces[3 * nf + k] = newid[m->faces[3 * f + k]]; nf++; }
        for (v = 0; v < m->n_vertices; v++)
            if (newid[v] >= 0) {
                memmove(m->positions + 3 * (size_t)newid[v], m->positions + 3 * (size_t)v, 3 * sizeof(float));
                if (m->normals) memmove(m->normals + 3 * (size_t)newid[v], m->normals + 3 * (size_t)v, 3 * sizeof(float));
                if (m->colors) memmove(m->colors + 4 * (size_t)newid[v], m->colors + 4 * (size_t)v, 4);
            }
        fprintf(stderr, "shapeflow: %s: kept the largest of %d pieces (%d of %d vertices)\n", name, nc, nv, m->n_vertices);
        m->n_vertices = nv; m->n_faces = nf;
        for (v = 0; v < n0; v++) if (keep[v] >= 0) keep[v] = newid[keep[v]];
        free(comp); free(newid); free(size);
    }
    *keep_out = keep;
    return 1;
}

static int check_pair_inputs(sf_context *ctx, const sf_mesh *x, const char *xn, const sf_mesh *y, const char *yn)
{
    return sf_match_check_input(ctx, x, xn, 4) == SF_OK && sf_match_check_input(ctx, y, yn, 4) == SF_OK;
}

/* The shipped model: tools/models/match.safetensors under the working directory, else next to
   the executable's ../tools/models (a build/shapeflow of a clone finds its own). */
static int default_model_path(char *out, size_t cap)
{
    char exe[1024];
    ssize_t n;
    snprintf(out, cap, "tools/models/match.safetensors");
    if (match_file_exists(out)) return 1;
    n = readlink("/proc/self/exe", exe, sizeof exe - 1);
    if (n > 0) {
        char *slash;
        exe[n] = 0;
        slash = strrchr(exe, '/');
        if (slash) {
            *slash = 0;
            snprintf(out, cap, "%s/../tools/models/match.safetensors", exe);
            if (match_file_exists(out)) return 1;
        }
    }
    return 0;
}

static int match_progress(void *user, const sf_match_progress *p)
{
    cli_progress *bar = (cli_progress *)user;
    char note[96];
    if (strcmp(p->stage, "fine-tune") == 0) {
        snprintf(note, sizeof note, "fine-tune, loss %.4f", p->loss);
        if (bar->total != 2 + p->total) bar->total = 2 + p->total;
        cli_progress_update(bar, 2 + p->done, note);
    } else if (strcmp(p->stage, "align") == 0) cli_progress_update(bar, 1, "aligned");
    else if (strcmp(p->stage, "patches") == 0) cli_progress_update(bar, 2, "patches");
    return 0;
}

/* X colored by position (PREFIX_x.ply), Y by the colors of its partners through the map (PREFIX_y.ply) */
static int write_color_plys(sf_context *ctx, const char *prefix, sf_mesh *x, sf_mesh *y, const int32_t *corr_yx)
{
    char path[1100];
    int v, k;
    if (sf_mesh_color_by_xyz(ctx, x, NULL) != SF_OK) return 0;
    if (!y->colors) { y->colors = (unsigned char *)calloc((size_t)y->n_vertices, 4); if (!y->colors) return 0; }
    for (v = 0; v < y->n_vertices; v++) {
        int s = corr_yx[v];
        for (k = 0; k < 3; k++) y->colors[4 * v + k] = s >= 0 ? x->colors[4 * s + k] : 150;
        y->colors[4 * v + 3] = 255;
    }
    snprintf(path, sizeof path, "%s_x.ply", prefix);
    if (sf_mesh_save(ctx, path, x, NULL) != SF_OK) return 0;
    snprintf(path, sizeof path, "%s_y.ply", prefix);
    return sf_mesh_save(ctx, path, y, NULL) == SF_OK;
}

static int cmd_match_run(int argc, char **argv)
{
    const char *xp = NULL, *yp = NULL, *method = "net", *out = NULL, *rev = NULL, *model_path = NULL, *png = NULL, *plys = NULL;
    int threads = 2, i, rc = EXIT_FAILED, finetune = 50, json = 0, readout = SF_MATCH_READ_ASSOCIATION, no_race = 0;
    float finetune_lr = 0;
    char model_buf[1100];
    sf_context ctx;
    sf_thread_pool *pool;
    sf_mesh x, y;
    sf_match_model model;
    sf_match_report rep;
    int32_t *c = NULL, *cr = NULL, *kx = NULL, *ky = NULL, *oc = NULL;
    int clean = 0, largest = 0, nx0, ny0, have_model = 0;
    double t0;
    memset(&x, 0, sizeof x); memset(&y, 0, sizeof y); memset(&model, 0, sizeof model); memset(&rep, 0, sizeof rep);
    for (i = 1; i < argc; i++) {
        if (is_help(argv[i])) { fputs(match_help, stdout); return EXIT_OK; }
        else if (strcmp(argv[i], "--clean") == 0) clean = 1;
        else if (strcmp(argv[i], "--largest-component") == 0) largest = 1;
        else if (strcmp(argv[i], "--method") == 0 && i + 1 < argc) method = argv[++i];
        else if (strcmp(argv[i], "--model") == 0 && i + 1 < argc) model_path = argv[++i];
        else if (strcmp(argv[i], "--finetune") == 0 && i + 1 < argc) {
            char *end;
            long v = strtol(argv[++i], &end, 10);
            if (*end || v < 0 || v > 100000) return usage_error("match: bad --finetune '%s' (epochs, 0: none)", argv[i]);
            finetune = (int)v;
        }
        else if (strcmp(argv[i], "--readout") == 0 && i + 1 < argc) {
            i++;
            if (strcmp(argv[i], "association") == 0) readout = SF_MATCH_READ_ASSOCIATION;
            else if (strcmp(argv[i], "deformation") == 0) readout = SF_MATCH_READ_DEFORMATION;
            else return usage_error("match: --readout is association or deformation, not '%s'", argv[i]);
        }
        else if (strcmp(argv[i], "--finetune-lr") == 0 && i + 1 < argc) {
            finetune_lr = (float)atof(argv[++i]);
            if (!(finetune_lr > 0 && finetune_lr < 1)) return usage_error("match: bad --finetune-lr '%s'", argv[i]);
        }
        else if (strcmp(argv[i], "--no-race") == 0) no_race = 1;
        else if (strcmp(argv[i], "-o") == 0 && i + 1 < argc) out = argv[++i];
        else if ((strcmp(argv[i], "--reverse-out") == 0 || strcmp(argv[i], "--reverse") == 0) && i + 1 < argc) rev = argv[++i];
        else if (strcmp(argv[i], "--png") == 0 && i + 1 < argc) png = argv[++i];
        else if (strcmp(argv[i], "--ply-colors") == 0 && i + 1 < argc) plys = argv[++i];
        else if (strcmp(argv[i], "--json") == 0) json = 1;
        else if (strcmp(argv[i], "--threads") == 0 && i + 1 < argc) threads = atoi(argv[++i]);
        else if (argv[i][0] == '-') return usage_error("match: unknown option '%s'", argv[i]);
        else if (!xp) xp = argv[i];
        else if (!yp) yp = argv[i];
        else return usage_error("match: one X and one Y, not also '%s'", argv[i]);
    }
    if (!xp || !yp) return usage_error("match: X and Y meshes are required%s", "");
    if (strcmp(method, "net") && strcmp(method, "rigid") && strcmp(method, "wks") && strcmp(method, "zoomout"))
        return usage_error("match: unknown method '%s' (have net, rigid, wks, zoomout)", method);
    if (!out) return usage_error("match: -o CORR.txt is required%s", "");
    memset(&ctx, 0, sizeof ctx);
    pool = match_attach_threads(&ctx, threads);
    if (strcmp(method, "net") == 0) {
        if (!model_path) {
            if (!default_model_path(model_buf, sizeof model_buf)) {
                fprintf(stderr, "shapeflow: match: no model: the shipped tools/models/match.safetensors is not found; pass --model M\n");
                goto done;
            }
            model_path = model_buf;
        }
        if (sf_match_model_load(&ctx, model_path, 0, &model) != SF_OK) { fail_ctx(&ctx); goto done; }
        have_model = 1;
    }
    if (!match_load_mesh(&ctx, xp, &x) || !match_load_mesh(&ctx, yp, &y)) { fail_ctx(&ctx); goto done; }
    nx0 = x.n_vertices; ny0 = y.n_vertices;
    if (!repair_mesh(&ctx, &x, clean, largest, &kx, xp) || !repair_mesh(&ctx, &y, clean, largest, &ky, yp)) { fail_ctx(&ctx); goto done; }
    if (!have_model && !check_pair_inputs(&ctx, &x, xp, &y, yp)) { fail_ctx(&ctx); goto done; }   /* sf_match checks its own */
    c = (int32_t *)malloc(sizeof(int32_t) * (size_t)x.n_vertices);
    cr = (int32_t *)malloc(sizeof(int32_t) * (size_t)y.n_vertices);
    oc = (int32_t *)malloc(sizeof(int32_t) * (size_t)(nx0 > ny0 ? nx0 : ny0));
    if (!c || !cr || !oc) { fprintf(stderr, "shapeflow: out of memory\n"); goto done; }
    t0 = now_seconds();
    if (have_model) {
        sf_match_options mo;
        cli_progress bar;
        memset(&mo, 0, sizeof mo);
        mo.finetune_epochs = finetune > 0 ? finetune : -1;
        mo.finetune_lr = finetune_lr;
        mo.race_ratio = no_race ? -1.0f : 0.0f;
        mo.readout = (sf_match_readout)readout;
        mo.progress = match_progress;
        mo.progress_user = &bar;
        cli_progress_start(&bar, "match", 2 + (finetune > 0 ? finetune : 0), "stages");
        if (sf_match(&ctx, &model, &x, &y, &mo, c, cr, &rep) != SF_OK) { cli_progress_end(&bar, 0, "failed"); fail_ctx(&ctx); goto done; }
        cli_progress_end(&bar, bar.total, "done");
        if (rep.clamped)
            fprintf(stderr, "shapeflow: match: warning: a mesh has fewer vertices than the model's %d, %d, %d patches: the levels are clamped\n",
                    model.counts[0], model.counts[1], model.counts[2]);
        if (rep.scale_x > 0 && rep.scale_y > 0 && (rep.scale_x / rep.scale_y > 10 || rep.scale_y / rep.scale_x > 10))
            fprintf(stderr, "shapeflow: match: note: the inputs' scales differ by %.0fx (normalized)\n",
                    rep.scale_x > rep.scale_y ? rep.scale_x / rep.scale_y : rep.scale_y / rep.scale_x);
    } else {
        if (!run_method(&ctx, method, &x, &y, c)) { fail_ctx(&ctx); goto done; }
        if ((rev || png || plys) && !run_method(&ctx, method, &y, &x, cr)) { fail_ctx(&ctx); goto done; }
    }
    {   /* written in the files' own vertex numbering: a vertex a repair dropped gets -1 */
        int32_t *back_y = (int32_t *)malloc(sizeof(int32_t) * (size_t)(y.n_vertices + 1)), *back_x = (int32_t *)malloc(sizeof(int32_t) * (size_t)(x.n_vertices + 1));
        int v;
        if (!back_x || !back_y) { free(back_x); free(back_y); fprintf(stderr, "shapeflow: out of memory\n"); goto done; }
        for (v = 0; v < ny0; v++) if (ky[v] >= 0) back_y[ky[v]] = v;
        for (v = 0; v < nx0; v++) if (kx[v] >= 0) back_x[kx[v]] = v;
        for (v = 0; v < nx0; v++) oc[v] = kx[v] >= 0 ? back_y[c[kx[v]]] : -1;
        if (sf_correspondence_save(&ctx, out, oc, nx0) != SF_OK) { free(back_x); free(back_y); fail_ctx(&ctx); goto done; }
        if (rev) {
            for (v = 0; v < ny0; v++) oc[v] = ky[v] >= 0 ? back_x[cr[ky[v]]] : -1;
            if (sf_correspondence_save(&ctx, rev, oc, ny0) != SF_OK) { free(back_x); free(back_y); fail_ctx(&ctx); goto done; }
        }
        free(back_x); free(back_y);
    }
    if (png && !write_preview(&ctx, png, &x, &y, cr)) { fail_ctx(&ctx); goto done; }
    if (plys && !write_color_plys(&ctx, plys, &x, &y, cr)) { fail_ctx(&ctx); goto done; }
    fprintf(stderr, "shapeflow: %s: %d -> %d vertices in %.2f s\n", method, x.n_vertices, y.n_vertices, now_seconds() - t0);
    if (json) {
        printf("{\"method\":\"%s\",\"x_vertices\":%d,\"y_vertices\":%d,\"seconds\":%.3f", method, x.n_vertices, y.n_vertices, now_seconds() - t0);
        if (have_model)
            printf(",\"model\":\"%s\",\"finetune_epochs\":%d,\"readout\":\"%s\",\"scale_x\":%.6g,\"scale_y\":%.6g,\"class\":\"%s\","
                   "\"prealign_residual\":%.6g,\"clamped\":%d,\"loss_before\":%.6g,\"loss_after\":%.6g,"
                   "\"seconds_prealign\":%.3f,\"seconds_prepare\":%.3f,\"seconds_finetune\":%.3f,\"seconds_inference\":%.3f,"
                   "\"candidates\":%d,\"initial_losses\":[%.6g,%.6g],\"raced\":%d,\"race_losses\":[%.6g,%.6g]",
                   model_path, finetune, readout == SF_MATCH_READ_DEFORMATION ? "deformation" : "association", rep.scale_x, rep.scale_y,
                   rep.class_index >= 0 ? model.class_name[rep.class_index] : "", rep.prealign_residual, rep.clamped, rep.loss_before,
                   rep.loss_after, rep.seconds_prealign, rep.seconds_prepare, rep.seconds_finetune, rep.seconds_inference,
                   rep.candidates, rep.initial_losses[0], rep.initial_losses[1], rep.raced, rep.race_losses[0], rep.race_losses[1]);
        printf("}\n");
    }
    rc = EXIT_OK;
done:
    free(c); free(cr); free(kx); free(ky); free(oc);
    sf_mesh_free(&x); sf_mesh_free(&y);
    if (have_model) sf_match_model_free(&model);
    sf_thread_pool_destroy(pool);
    sf_context_release(&ctx);
    return rc;
}

static void print_eval_json(FILE *f, const sf_match_eval *e)
{
    int k;
    fprintf(f, "{\"evaluated\":%d,\"unmatched\":%d,\"mean_geodesic_error\":%.6f,\"mean_error_over_diameter\":%.6f,\"auc\":%.6f,"
               "\"cycle_error\":", e->n_evaluated, e->n_unmatched, e->mean_error, e->mean_error_diameter, e->auc);
    if (e->cycle_error == e->cycle_error) fprintf(f, "%.6f", e->cycle_error); else fprintf(f, "null");
    fprintf(f, ",\"sqrt_area_y\":%.6g,\"diameter_y\":%.6g,\"seconds\":%.4f,\"pck_t\":[", e->sqrt_area_y, e->diameter_y, e->seconds);
    for (k = 0; k < e->n_pck; k++) fprintf(f, "%s%.4g", k ? "," : "", e->pck_t[k]);
    fprintf(f, "],\"pck\":[");
    for (k = 0; k < e->n_pck; k++) fprintf(f, "%s%.5f", k ? "," : "", e->pck[k]);
    fprintf(f, "]}");
}

static int write_pck_svg(sf_context *ctx, const char *path, const char *title, const char *const *names, const sf_match_eval *evals, int n)
{
    sf_plot_series s[16];
    double xs[16][SF_MATCH_PCK_MAX];
    sf_plot p;
    int i, k;
    if (n > 16) n = 16;
    for (i = 0; i < n; i++) {
        for (k = 0; k < evals[i].n_pck; k++) xs[i][k] = evals[i].pck_t[k];
        s[i].name = names[i]; s[i].x = xs[i]; s[i].y = evals[i].pck; s[i].n = evals[i].n_pck; s[i].dashed = 0;
    }
    memset(&p, 0, sizeof p);
    p.title = title; p.xlabel = "geodesic error / diameter"; p.ylabel = "fraction of vertices";
    p.series = s; p.n_series = n; p.fixed_y = 1; p.ymin = 0; p.ymax = 1;
    return sf_svg_plot(ctx, path, &p) == SF_OK;
}

static void print_eval_table(FILE *f, char names[][32], const sf_match_eval *mean, const double *times, const double *cycle,
                             const int *n_cycle, int n_methods, int n_pairs)
{
    int m;
    fprintf(f, "| method | mean geodesic error | / diameter | AUC | cycle error | s / pair |\n|---|---|---|---|---|---|\n");
    for (m = 0; m < n_methods; m++) {
        char cy[32];
        if (n_cycle[m]) snprintf(cy, sizeof cy, "%.4f", cycle[m] / n_cycle[m]); else snprintf(cy, sizeof cy, "-");
        fprintf(f, "| %s | %.4f | %.4f | %.3f | %s | %.2f |\n", names[m], mean[m].mean_error, mean[m].mean_error_diameter, mean[m].auc, cy,
                times[m] / n_pairs);
    }
}

static int eval_dir(int argc, char **argv, const char *dir)
{
    const char *methods = "rigid,wks,zoomout", *md = NULL, *svg = NULL, *model_path = NULL, *net_name = "net";
    char names[8][32], path[1400], mf[1400], model_buf[1100];
    const char *name_ptr[8];
    int json = 0, n_methods = 0, i, p, m, n_pairs = 0, threads = 2, rc = EXIT_FAILED, finetune = 50, readout = 0, have_model = 0, max_pairs = 1 << 30;
    float finetune_lr = 0;
    int n_cycle[8];
    sf_context ctx;
    sf_thread_pool *pool;
    sf_match_model model;
    sf_match_eval mean[8];
    double sums[8][4], times[8], cycle[8];
    FILE *f;
    memset(sums, 0, sizeof sums); memset(times, 0, sizeof times); memset(mean, 0, sizeof mean);
    memset(cycle, 0, sizeof cycle); memset(n_cycle, 0, sizeof n_cycle); memset(&model, 0, sizeof model);
    for (i = 2; i < argc; i++) {
        if (strcmp(argv[i], "--dir") == 0) { i++; continue; }
        if (strcmp(argv[i], "--methods") == 0 && i + 1 < argc) methods = argv[++i];
        else if (strcmp(argv[i], "--md") == 0 && i + 1 < argc) md = argv[++i];
        else if (strcmp(argv[i], "--svg") == 0 && i + 1 < argc) svg = argv[++i];
        else if (strcmp(argv[i], "--json") == 0) json = 1;
        else if (strcmp(argv[i], "--threads") == 0 && i + 1 < argc) threads = atoi(argv[++i]);
        else if (strcmp(argv[i], "--model") == 0 && i + 1 < argc) model_path = argv[++i];
        else if (strcmp(argv[i], "--net-name") == 0 && i + 1 < argc) net_name = argv[++i];
        else if (strcmp(argv[i], "--finetune-lr") == 0 && i + 1 < argc) { finetune_lr = (float)atof(argv[++i]); if (!(finetune_lr > 0 && finetune_lr < 1)) return usage_error("match eval: bad --finetune-lr '%s'", argv[i]); }
        else if (strcmp(argv[i], "--pairs") == 0 && i + 1 < argc) { max_pairs = atoi(argv[++i]); if (max_pairs < 1) return usage_error("match eval: bad --pairs '%s'", argv[i]); }
        else if (strcmp(argv[i], "--finetune") == 0 && i + 1 < argc) { finetune = atoi(argv[++i]); if (finetune < 0) return usage_error("match eval: bad --finetune '%s'", argv[i]); }
        else if (strcmp(argv[i], "--readout") == 0 && i + 1 < argc) {
            i++;
            if (strcmp(argv[i], "association") == 0) readout = SF_MATCH_READ_ASSOCIATION;
            else if (strcmp(argv[i], "deformation") == 0) readout = SF_MATCH_READ_DEFORMATION;
            else return usage_error("match eval: --readout is association or deformation, not '%s'", argv[i]);
        }
        else return usage_error("match eval --dir: unknown option '%s'", argv[i]);
    }
    {
        const char *s = methods;
        while (*s && n_methods < 8) {
            size_t len = strcspn(s, ",");
            if (len == 0 || len >= sizeof names[0]) return usage_error("match eval: bad --methods list '%s'", methods);
            memcpy(names[n_methods], s, len); names[n_methods][len] = 0;
            name_ptr[n_methods] = names[n_methods];
            n_methods++;
            s += len + (s[len] == ',');
        }
    }
    memset(&ctx, 0, sizeof ctx);
    pool = match_attach_threads(&ctx, threads);
    for (p = 0; p < max_pairs; p++) {
        char pd[1000], rp[1400];
        sf_mesh x, y, yc;
        int32_t *gt = NULL, *c = NULL;
        int have_clean;
        if (strlen(dir) > 900) { fprintf(stderr, "shapeflow: match eval: directory name too long\n"); goto out; }
        snprintf(pd, sizeof pd, "%s/pair_%04d", dir, p);
        snprintf(path, sizeof path, "%s/gt.txt", pd);
        if (!match_file_exists(path)) break;
        memset(&yc, 0, sizeof yc);
        snprintf(mf, sizeof mf, "%s/x.ply", pd); if (!match_file_exists(mf)) snprintf(mf, sizeof mf, "%s/x.off", pd);
        if (!match_load_mesh(&ctx, mf, &x)) { fail_ctx(&ctx); goto out; }
        snprintf(mf, sizeof mf, "%s/y.ply", pd); if (!match_file_exists(mf)) snprintf(mf, sizeof mf, "%s/y.off", pd);
        if (!match_load_mesh(&ctx, mf, &y)) { fail_ctx(&ctx); goto out; }
        snprintf(mf, sizeof mf, "%s/y_clean.ply", pd); if (!match_file_exists(mf)) snprintf(mf, sizeof mf, "%s/y_clean.off", pd);
        have_clean = match_file_exists(mf) && match_load_mesh(&ctx, mf, &yc);
        gt = (int32_t *)malloc(sizeof(int32_t) * (size_t)x.n_vertices);
        c = (int32_t *)malloc(sizeof(int32_t) * (size_t)x.n_vertices);
        if (!gt || !c || sf_correspondence_load(&ctx, path, x.n_vertices, y.n_vertices, 1, gt) != SF_OK) { fail_ctx(&ctx); goto out; }
        for (m = 0; m < n_methods; m++) {
            sf_match_eval e;
            sf_match_eval_options eo;
            double t = 0;
            int k;
            snprintf(path, sizeof path, "%s/corr_%s.txt", pd, names[m]);
            snprintf(rp, sizeof rp, "%s/corr_%s_yx.txt", pd, names[m]);
            if (!match_file_exists(path)) {   /* run the method, keep its answer and its time */
                char tp[1500];
                double t0 = now_seconds();
                if (strcmp(names[m], net_name) == 0) {
                    sf_match_options mo;
                    int32_t *cr = (int32_t *)malloc(sizeof(int32_t) * (size_t)y.n_vertices);
                    if (!have_model) {
                        if (!model_path && !default_model_path(model_buf, sizeof model_buf)) { fprintf(stderr, "shapeflow: match eval: no model (pass --model M)\n"); free(cr); goto out; }
                        if (!model_path) model_path = model_buf;
                        if (sf_match_model_load(&ctx, model_path, 0, &model) != SF_OK) { free(cr); fail_ctx(&ctx); goto out; }
                        have_model = 1;
                    }
                    memset(&mo, 0, sizeof mo);
                    mo.finetune_epochs = finetune > 0 ? finetune : -1;
                    mo.finetune_lr = finetune_lr;
                    mo.readout = (sf_match_readout)readout;
                    if (!cr || sf_match(&ctx, &model, &x, &y, &mo, c, cr, NULL) != SF_OK) { free(cr); fail_ctx(&ctx); goto out; }
                    if (sf_correspondence_save(&ctx, rp, cr, y.n_vertices) != SF_OK) { free(cr); fail_ctx(&ctx); goto out; }
                    free(cr);
                } else if (!run_method(&ctx, names[m], &x, &y, c)) { fail_ctx(&ctx); goto out; }
                t = now_seconds() - t0;
                if (sf_correspondence_save(&ctx, path, c, x.n_vertices) != SF_OK) { fail_ctx(&ctx); goto out; }
                snprintf(tp, sizeof tp, "%s/corr_%s.seconds", pd, names[m]);
                f = fopen(tp, "w");
                if (f) { fprintf(f, "%.4f\n", t); fclose(f); }
            } else {
                char tp[1500], buf[64];
                if (sf_correspondence_load(&ctx, path, x.n_vertices, y.n_vertices, 1, c) != SF_OK) { fail_ctx(&ctx); goto out; }
                snprintf(tp, sizeof tp, "%s/corr_%s.seconds", pd, names[m]);
                if (read_text_file(tp, buf, sizeof buf)) t = atof(buf);
            }
            memset(&eo, 0, sizeof eo);
            if (have_clean) eo.y_geodesic = &yc;
            {   /* the reverse map, where the method wrote one, gives the cycle error */
                int32_t *cr = NULL;
                if (match_file_exists(rp)) {
                    cr = (int32_t *)malloc(sizeof(int32_t) * (size_t)y.n_vertices);
                    if (!cr || sf_correspondence_load(&ctx, rp, y.n_vertices, x.n_vertices, 1, cr) != SF_OK) { free(cr); fail_ctx(&ctx); goto out; }
                }
                if (sf_match_evaluate(&ctx, &x, &y, c, gt, cr, &eo, &e, NULL) != SF_OK) { free(cr); fail_ctx(&ctx); goto out; }
                if (cr && isfinite(e.cycle_error)) { cycle[m] += e.cycle_error; n_cycle[m]++; }
                free(cr);
            }
            sums[m][0] += e.mean_error; sums[m][1] += e.mean_error_diameter; sums[m][2] += e.auc; times[m] += t;
            if (p == 0) mean[m] = e;
            else for (k = 0; k < e.n_pck; k++) mean[m].pck[k] += e.pck[k];
        }
        free(gt); free(c);
        sf_mesh_free(&x); sf_mesh_free(&y); sf_mesh_free(&yc);
        n_pairs++;
        fprintf(stderr, "\rshapeflow: match eval: %d pairs", n_pairs);
    }
    fprintf(stderr, "\n");
    if (!n_pairs) { fprintf(stderr, "shapeflow: match eval: no pair_NNNN/gt.txt in %s\n", dir); goto out; }
    for (m = 0; m < n_methods; m++) {
        int k;
        for (k = 0; k < mean[m].n_pck; k++) mean[m].pck[k] /= n_pairs;
        mean[m].mean_error = sums[m][0] / n_pairs; mean[m].mean_error_diameter = sums[m][1] / n_pairs; mean[m].auc = sums[m][2] / n_pairs;
    }
    if (json) {
        printf("{\"dir\":"); json_string(stdout, dir); printf(",\"pairs\":%d,\"methods\":[", n_pairs);
        for (m = 0; m < n_methods; m++)
            printf("%s{\"method\":\"%s\",\"mean_geodesic_error\":%.5f,\"mean_error_over_diameter\":%.5f,\"auc\":%.4f,\"seconds_per_pair\":%.3f,\"cycle_error\":%.5f}",
                   m ? "," : "", names[m], mean[m].mean_error, mean[m].mean_error_diameter, mean[m].auc, times[m] / n_pairs,
                   n_cycle[m] ? cycle[m] / n_cycle[m] : -1.0);
        printf("]}\n");
    } else {
        print_eval_table(stdout, names, mean, times, cycle, n_cycle, n_methods, n_pairs);
    }
    if (md) {
        f = fopen(md, "w");
        if (!f) { fprintf(stderr, "shapeflow: cannot write %s\n", md); goto out; }
        fprintf(f, "%d pairs of %s\n\n", n_pairs, dir);
        print_eval_table(f, names, mean, times, cycle, n_cycle, n_methods, n_pairs);
        fclose(f);
    }
    if (svg && !write_pck_svg(&ctx, svg, dir, name_ptr, mean, n_methods)) { fail_ctx(&ctx); goto out; }
    rc = EXIT_OK;
out:
    if (have_model) sf_match_model_free(&model);
    sf_thread_pool_destroy(pool);
    sf_context_release(&ctx);
    return rc;
}

static int cmd_match_eval(int argc, char **argv)
{
    const char *pos[4] = {NULL, NULL, NULL, NULL}, *rev = NULL, *yg = NULL, *svg = NULL;
    int np = 0, json = 0, i, threads = 2, rc = EXIT_FAILED;
    sf_context ctx;
    sf_thread_pool *pool;
    sf_mesh x, y, ygm;
    int32_t *c = NULL, *gt = NULL, *cr = NULL;
    sf_match_eval e;
    sf_match_eval_options eo;
    for (i = 2; i < argc; i++) {
        if (is_help(argv[i])) { fputs(match_help, stdout); return EXIT_OK; }
        if (strcmp(argv[i], "--dir") == 0 && i + 1 < argc) return eval_dir(argc, argv, argv[i + 1]);
    }
    for (i = 2; i < argc; i++) {
        if (strcmp(argv[i], "--reverse") == 0 && i + 1 < argc) rev = argv[++i];
        else if (strcmp(argv[i], "--y-geodesic") == 0 && i + 1 < argc) yg = argv[++i];
        else if (strcmp(argv[i], "--svg") == 0 && i + 1 < argc) svg = argv[++i];
        else if (strcmp(argv[i], "--json") == 0) json = 1;
        else if (strcmp(argv[i], "--threads") == 0 && i + 1 < argc) threads = atoi(argv[++i]);
        else if (argv[i][0] == '-' && argv[i][1]) return usage_error("match eval: unknown option '%s'", argv[i]);
        else if (np < 4) pos[np++] = argv[i];
        else return usage_error("match eval: too many arguments ('%s')", argv[i]);
    }
    if (np != 4) return usage_error("match eval: X Y CORR.txt GT.txt are required (or --dir DIR)%s", "");
    memset(&ctx, 0, sizeof ctx);
    memset(&ygm, 0, sizeof ygm);
    memset(&x, 0, sizeof x); memset(&y, 0, sizeof y);
    pool = match_attach_threads(&ctx, threads);
    if (!match_load_mesh(&ctx, pos[0], &x) || !match_load_mesh(&ctx, pos[1], &y)) { fail_ctx(&ctx); goto done; }
    if (!check_pair_inputs(&ctx, &x, pos[0], &y, pos[1])) { fail_ctx(&ctx); goto done; }
    if (yg && !match_load_mesh(&ctx, yg, &ygm)) { fail_ctx(&ctx); goto done; }
    if (yg && ygm.n_vertices != y.n_vertices) { fprintf(stderr, "shapeflow: %s has %d vertices, Y (%s) has %d: the geodesic mesh must be Y before gluing\n", yg, ygm.n_vertices, pos[1], y.n_vertices); goto done; }
    c = (int32_t *)malloc(sizeof(int32_t) * (size_t)x.n_vertices);
    gt = (int32_t *)malloc(sizeof(int32_t) * (size_t)x.n_vertices);
    cr = (int32_t *)malloc(sizeof(int32_t) * (size_t)y.n_vertices);
    if (!c || !gt || !cr) { fprintf(stderr, "shapeflow: out of memory\n"); goto done; }
    if (sf_correspondence_load(&ctx, pos[2], x.n_vertices, y.n_vertices, 1, c) != SF_OK ||
        sf_correspondence_load(&ctx, pos[3], x.n_vertices, y.n_vertices, 1, gt) != SF_OK ||
        (rev && sf_correspondence_load(&ctx, rev, y.n_vertices, x.n_vertices, 1, cr) != SF_OK)) { fail_ctx(&ctx); goto done; }
    memset(&eo, 0, sizeof eo);
    if (yg) eo.y_geodesic = &ygm;
    if (sf_match_evaluate(&ctx, &x, &y, c, gt, rev ? cr : NULL, &eo, &e, NULL) != SF_OK) { fail_ctx(&ctx); goto done; }
    if (json) { print_eval_json(stdout, &e); printf("\n"); }
    else {
        printf("vertices with ground truth  %d (%d unmatched)\n", e.n_evaluated, e.n_unmatched);
        printf("mean geodesic error         %.4f x sqrt(area Y)   %.4f x diameter\n", e.mean_error, e.mean_error_diameter);
        printf("PCK AUC (t <= %.2f)          %.3f\n", e.pck_t[e.n_pck - 1], e.auc);
        if (rev) printf("cycle error X->Y->X         %.4f x sqrt(area X)\n", e.cycle_error);
        printf("time                        %.3f s\n", e.seconds);
    }
    if (svg) {
        const char *nm[1];
        nm[0] = pos[2];
        if (!write_pck_svg(&ctx, svg, "PCK", nm, &e, 1)) { fail_ctx(&ctx); goto done; }
    }
    rc = EXIT_OK;
done:
    free(c); free(gt); free(cr);
    sf_mesh_free(&x); sf_mesh_free(&y); sf_mesh_free(&ygm);
    sf_thread_pool_destroy(pool);
    sf_context_release(&ctx);
    return rc;
}

static int cmd_match_eigs(int argc, char **argv)
{
    const char *path = NULL;
    int k = 50, json = 0, i, rc = EXIT_FAILED;
    sf_context ctx;
    sf_mesh m;
    sf_laplacian L;
    sf_eigen_options eo;
    sf_eigen_report er;
    double *val = NULL, *vec = NULL, t0;
    for (i = 2; i < argc; i++) {
        if (is_help(argv[i])) { fputs(match_help, stdout); return EXIT_OK; }
        else if (strcmp(argv[i], "--k") == 0 && i + 1 < argc) { if ((k = parse_count(argv[++i])) < 1) return usage_error("match eigs: --k wants a positive count, not '%s'", argv[i]); }
        else if (strcmp(argv[i], "--json") == 0) json = 1;
        else if (argv[i][0] == '-') return usage_error("match eigs: unknown option '%s'", argv[i]);
        else path = argv[i];
    }
    if (!path) return usage_error("match eigs: MESH is required%s", "");
    memset(&ctx, 0, sizeof ctx);
    memset(&L, 0, sizeof L);
    if (!match_load_mesh(&ctx, path, &m)) { fail_ctx(&ctx); return EXIT_FAILED; }
    if (sf_match_check_input(&ctx, &m, path, k + 1) != SF_OK) { fail_ctx(&ctx); goto done; }
    val = (double *)malloc(sizeof(double) * (size_t)k);
    vec = (double *)malloc(sizeof(double) * (size_t)k * m.n_vertices);
    if (!val || !vec) { fprintf(stderr, "shapeflow: out of memory\n"); goto done; }
    t0 = now_seconds();
    memset(&eo, 0, sizeof eo);
    eo.k = k;
    if (sf_mesh_cotan_laplacian(&ctx, &m, &L) != SF_OK || sf_laplacian_eigs(&ctx, &L, &eo, val, vec, &er) != SF_OK) { fail_ctx(&ctx); goto done; }
    if (json) {
        printf("{\"mesh\":"); json_string(stdout, path);
        printf(",\"vertices\":%d,\"k\":%d,\"seconds\":%.4f,\"factor_seconds\":%.4f,\"lanczos_steps\":%d,\"converged\":%d,\"values\":[",
               m.n_vertices, k, now_seconds() - t0, er.factor_seconds, er.lanczos_steps, er.converged);
        for (i = 0; i < k; i++) printf("%s%.10g", i ? "," : "", val[i]);
        printf("]}\n");
    } else {
        for (i = 0; i < k; i++) printf("%d %.10g\n", i, val[i]);
        fprintf(stderr, "shapeflow: %d eigenpairs of %d vertices in %.3f s (%d Lanczos steps)\n", k, m.n_vertices, now_seconds() - t0, er.lanczos_steps);
    }
    rc = EXIT_OK;
done:
    free(val); free(vec);
    sf_laplacian_free(&L);
    sf_mesh_free(&m);
    sf_context_release(&ctx);
    return rc;
}

static int cmd_match_real(int argc, char **argv)
{
    const char *meshes[32], *out_dir = NULL;
    int n_meshes = 0, per = 2, verts = 5000, preview = 0, threads = 2, i, p, n_pairs = 0, rc = EXIT_FAILED;
    uint64_t seed = 1;
    sf_context ctx;
    sf_thread_pool *pool;
    FILE *man = NULL;
    char path[1200], tmp[1300];
    for (i = 2; i < argc; i++) {
        if (is_help(argv[i])) { fputs(match_help, stdout); return EXIT_OK; }
        else if (strcmp(argv[i], "--pairs-per-mesh") == 0 && i + 1 < argc) { if ((per = parse_count(argv[++i])) < 1 || per > 7) return usage_error("match real: --pairs-per-mesh must be in [1, 7], not '%s'", argv[i]); }
        else if (strcmp(argv[i], "--verts") == 0 && i + 1 < argc) { verts = parse_count(argv[++i]); if (verts < 1000 || verts > 15000) return usage_error("match real: --verts must be in [1000, 15000], not '%s'", argv[i]); }
        else if (strcmp(argv[i], "--seed") == 0 && i + 1 < argc) seed = strtoull(argv[++i], NULL, 10);
        else if (strcmp(argv[i], "--preview") == 0) preview = 1;
        else if (strcmp(argv[i], "--threads") == 0 && i + 1 < argc) threads = atoi(argv[++i]);
        else if (strcmp(argv[i], "-o") == 0 && i + 1 < argc) out_dir = argv[++i];
        else if (argv[i][0] == '-') return usage_error("match real: unknown option '%s'", argv[i]);
        else if (n_meshes < 32) meshes[n_meshes++] = argv[i];
    }
    if (!n_meshes || !out_dir) return usage_error("match real: MESH ... and -o DIR are required%s", "");
    if (make_dir(out_dir) != 0) { fprintf(stderr, "shapeflow: match real: cannot create %s\n", out_dir); return EXIT_FAILED; }
    memset(&ctx, 0, sizeof ctx);
    pool = match_attach_threads(&ctx, threads);
    snprintf(path, sizeof path, "%s/manifest.json", out_dir);
    snprintf(tmp, sizeof tmp, "%s.tmp", path);
    man = fopen(tmp, "w");
    if (!man) { fprintf(stderr, "shapeflow: cannot write %s\n", tmp); goto out; }
    fprintf(man, "{\"format\":\"shapeflow-match-pairs/1\",\"class\":\"real\",\"split\":\"test\",\"seed\":%llu,\"verts\":%d,\"pairs\":[", (unsigned long long)seed, verts);
    for (i = 0; i < n_meshes; i++) {
        sf_mesh m;
        memset(&m, 0, sizeof m);
        if (!match_load_mesh(&ctx, meshes[i], &m)) { fail_ctx(&ctx); goto out; }
        if (sf_mesh_check_closed_manifold(&ctx, &m, NULL) != SF_OK) {
            fprintf(stderr, "shapeflow: match real: skipping %s: %s\n", meshes[i], ctx.message);
            sf_mesh_free(&m);
            continue;
        }
        {   /* a fine reference, so that the bend is smooth and remeshing has detail to follow */
            float c[3], s;
            sf_mesh_normalize(&ctx, &m, c, &s);
            while (m.n_vertices < 20000 && sf_mesh_subdivide(&ctx, &m) == SF_OK) {}
        }
        for (p = 0; p < per; p++) {
            sf_bend_options bo;
            sf_bend_report br;
            sf_mesh bent, x, y;
            sf_surface_locs xl, yl;
            sf_remesh_options ro;
            int32_t *gt = NULL, *gy = NULL;
            char pd[1200], f[1300];
            memset(&bo, 0, sizeof bo); memset(&bent, 0, sizeof bent); memset(&ro, 0, sizeof ro);
            bo.limb = p; bo.seed = seed * 131 + (uint64_t)i * 17 + (uint64_t)p;
            if (sf_mesh_bend_limb(&ctx, &m, &bo, &bent, &br) != SF_OK) { fail_ctx(&ctx); sf_mesh_free(&m); goto out; }
            ro.target_vertices = verts; ro.seed = bo.seed * 2 + 1;
            if (sf_mesh_remesh(&ctx, &m, &ro, &x, &xl, NULL) != SF_OK) { fail_ctx(&ctx); goto out; }
            ro.seed = bo.seed * 2 + 2;
            {   /* Y: the bent shape remeshed; its places on the bent mesh are places on the original too */
                sf_mesh yr;
                if (sf_mesh_remesh(&ctx, &bent, &ro, &yr, &yl, NULL) != SF_OK) { fail_ctx(&ctx); goto out; }
                y = yr;
            }
            gt = (int32_t *)malloc(sizeof(int32_t) * (size_t)x.n_vertices);
            gy = (int32_t *)malloc(sizeof(int32_t) * (size_t)y.n_vertices);
            if (!gt || !gy || sf_body_ground_truth(&ctx, &bent, &xl, &yl, 0, gt) != SF_OK || sf_body_ground_truth(&ctx, &m, &yl, &xl, 0, gy) != SF_OK) { fail_ctx(&ctx); goto out; }
            snprintf(pd, sizeof pd, "%s/pair_%04d", out_dir, n_pairs);
            if (make_dir(pd) != 0) { fprintf(stderr, "shapeflow: cannot create %s\n", pd); goto out; }
            snprintf(f, sizeof f, "%s/x.ply", pd);
            if (sf_mesh_save(&ctx, f, &x, NULL) != SF_OK) { fail_ctx(&ctx); goto out; }
            snprintf(f, sizeof f, "%s/y.ply", pd);
            if (sf_mesh_save(&ctx, f, &y, NULL) != SF_OK) { fail_ctx(&ctx); goto out; }
            snprintf(f, sizeof f, "%s/gt.txt", pd);
            if (sf_correspondence_save(&ctx, f, gt, x.n_vertices) != SF_OK) { fail_ctx(&ctx); goto out; }
            snprintf(f, sizeof f, "%s/gt_yx.txt", pd);
            if (sf_correspondence_save(&ctx, f, gy, y.n_vertices) != SF_OK) { fail_ctx(&ctx); goto out; }
            if (preview) { snprintf(f, sizeof f, "%s/preview.png", pd); if (!write_preview(&ctx, f, &x, &y, gy)) { fail_ctx(&ctx); goto out; } }
            fprintf(man, "%s\n{\"dir\":\"pair_%04d\",\"mesh\":", n_pairs ? "," : "", n_pairs);
            json_string(man, meshes[i]);
            fprintf(man, ",\"limb\":%d,\"tip\":%d,\"angle_degrees\":%.2f,\"joint_perimeter\":%.5f,\"limb_vertices\":%d,\"x_vertices\":%d,\"y_vertices\":%d}",
                    p, br.tip, br.angle_degrees, br.joint_perimeter, br.limb_vertices, x.n_vertices, y.n_vertices);
            fprintf(stderr, "shapeflow: %s limb %d: %.0f degrees at a %.3f-long cross-section (%d vertices turn)\n", meshes[i], p, br.angle_degrees, br.joint_perimeter, br.limb_vertices);
            n_pairs++;
            free(gt); free(gy);
            sf_mesh_free(&bent); sf_mesh_free(&x); sf_mesh_free(&y);
            sf_surface_locs_free(&xl); sf_surface_locs_free(&yl);
        }
        sf_mesh_free(&m);
    }
    fprintf(man, "]}\n");
    if (fclose(man) != 0 || rename(tmp, path) != 0) { man = NULL; fprintf(stderr, "shapeflow: cannot write %s\n", path); goto out; }
    man = NULL;
    printf("%d pairs in %s\n", n_pairs, out_dir);
    rc = n_pairs ? EXIT_OK : EXIT_FAILED;
out:
    if (man) fclose(man);
    sf_thread_pool_destroy(pool);
    sf_context_release(&ctx);
    return rc;
}

int cmd_match(int argc, char **argv)
{
    if (argc < 2 || is_help(argv[1])) { fputs(match_help, argc < 2 ? stderr : stdout); return argc < 2 ? EXIT_USAGE : EXIT_OK; }
    if (strcmp(argv[1], "data") == 0) return cmd_match_data(argc, argv);
    if (strcmp(argv[1], "eval") == 0) return cmd_match_eval(argc, argv);
    if (strcmp(argv[1], "eigs") == 0) return cmd_match_eigs(argc, argv);
    if (strcmp(argv[1], "real") == 0) return cmd_match_real(argc, argv);
    if (strcmp(argv[1], "train") == 0) return cmd_match_train(argc, argv);
    if (strcmp(argv[1], "export") == 0) return cmd_match_export(argc, argv);
    if (strcmp(argv[1], "bench") == 0) return cmd_match_bench(argc, argv);
    return cmd_match_run(argc, argv);
}
