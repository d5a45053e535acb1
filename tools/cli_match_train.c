/* shapeflow match train: the matching networks trained without ground truth on generated pairs
   (the shapes of every pair of the --data directories, paired anew across identities and poses of
   a class), on the trainer: Adam, gradient clipping, the paper's schedule, validation loss and
   validation geodesic error an epoch, the best-by-validation weights kept, exact resume. */
#define SF_THREADS   /* the pool's declarations (its code: the implementation, tools/shapeflow.c or build/obj/shapeflow.o) */
#include "cli.h"
#include <errno.h>
#include <math.h>
#include <stdlib.h>
#include <string.h>

static const char *train_help =
"usage: shapeflow match train --data DIR[,DIR...] [--val DIR[,DIR...]] [--epochs N | --minutes M | --steps N]\n"
"                             [--threads T] [--resume] [--seed S] [--levels 4] [--widths 32,32,64,128,256]\n"
"                             [--rotation 6d|axis-angle] [--no-deformation] [--no-reconstruction] [--augment DEG]\n"
"                             [--select loss|error] [--lr LR] [--val-pairs N] [--checkpoint-every N] [--float16]\n"
"                             -o MODEL.safetensors\n"
"\n"
"Trains the matching networks (association + deformation) on the shapes of generated pairs\n"
"(`shapeflow match data`), unsupervised: the loss never sees the ground truth. Each step draws two\n"
"shapes of one class (different identities and poses) by the run's seed. An epoch is half as many\n"
"steps as there are shapes. Adam with gradient clipping at 1 and the paper's rates (1e-3 the first\n"
"epoch, 5e-4 to the tenth, 2.5e-4 after; --lr scales them). After every epoch: the loss and the\n"
"mean geodesic error (argmax of the finest map, / sqrt(area)) on the --val pairs, which read their\n"
"gt.txt for that alone. The model keeps the weights of the best validation (--select: the loss, as\n"
"the paper, or the error). MODEL.last.safetensors holds the last state for --resume; MODEL.log.jsonl\n"
"the steps and validations. Ctrl-C stops at the next step with the state saved.\n"
"  --checkpoint-every N  steps between saves of the last state (default 100: a crash loses at most\n"
"                    that many; Ctrl-C loses none)\n"
"  --augment DEG     turn each shape by its own random rotation of at most DEG degrees (default 10):\n"
"                    the slack the rigid pre-alignment of `shapeflow match` leaves\n"
"  --no-deformation, --no-reconstruction, --levels: the ablations of the supplementary's Tables 2, 3\n";

#define MT_MAX_VAL 64
typedef struct mt_val {
    sf_mesh x, y;
    sf_match_shape sx, sy;
    int32_t *gt, *corr;
} mt_val;

typedef struct mt_job {
    sf_context *ctx;
    sf_match_model model;
    int n_shapes, cap_shapes;
    sf_match_shape *shapes;
    int *cls;
    int n_classes;
    int class_count[SF_MATCH_MAX_CLASSES];
    int *members[SF_MATCH_MAX_CLASSES];
    int n_val;
    mt_val val[MT_MAX_VAL];
    int cur_x, cur_y;
    sf_match_loss_weights w;
    float augment;
    int select_error;
    sf_tape vtape;
    cli_progress bar;
    double last_val, last_err;
    FILE *log;
} mt_job;

static sf_result mt_batch(void *user, sf_context *ctx, const sf_train_batch *b)
{
    mt_job *J = (mt_job *)user;
    sf_rng rng;
    int c, total = 0, pick, i, j;
    (void)ctx;
    sf_rng_seed(&rng, b->seed, 0x7061697273ULL);
    for (c = 0; c < J->n_classes; c++) if (J->class_count[c] >= 2) total += J->class_count[c];
    pick = (int)sf_rng_below(&rng, (uint32_t)total);
    for (c = 0; c < J->n_classes; c++) {
        if (J->class_count[c] < 2) continue;
        if (pick < J->class_count[c]) break;
        pick -= J->class_count[c];
    }
    i = pick;
    j = (int)sf_rng_below(&rng, (uint32_t)(J->class_count[c] - 1));
    if (j >= i) j++;
    J->cur_x = J->members[c][i];
    J->cur_y = J->members[c][j];
    return SF_OK;
}

static void mt_metrics(const sf_match_loss_terms *T, int levels, sf_train_metrics *m)
{
    double g = 0, cy = 0, r = 0, ma = 0, ri = 0;
    int l;
    for (l = 0; l < levels; l++) { g += T->geodesic[l]; cy += T->cycle[l]; r += T->reconstruction[l]; ma += T->matching[l]; ri += T->rigidity[l]; }
    sf_train_metric(m, "geodesic", g);
    sf_train_metric(m, "cycle", cy);
    sf_train_metric(m, "reconstruction", r);
    sf_train_metric(m, "matching", ma);
    sf_train_metric(m, "rigidity", ri);
}

static sf_tensor *mt_loss(void *user, sf_tape *t, const sf_train_batch *b, sf_train_metrics *metrics)
{
    mt_job *J = (mt_job *)user;
    sf_match_loss_terms terms;
    sf_tensor *loss = sf_match_pair_loss(t, &J->model.net, &J->shapes[J->cur_x], &J->shapes[J->cur_y], &J->w, J->augment, b->seed, &terms);
    if (loss) mt_metrics(&terms, J->model.net.n_levels, metrics);
    return loss;
}

static sf_result mt_validate(void *user, sf_tape *t, const sf_train_batch *b, double *val_loss, sf_train_metrics *metrics)
{
    mt_job *J = (mt_job *)user;
    double loss_sum = 0, err_sum = 0;
    int k, n = 0;
    (void)t;
    for (k = b->shard; k < J->n_val; k += b->n_shards) {
        mt_val *v = &J->val[k];
        sf_matchnet_output out;
        sf_tensor *loss;
        sf_match_eval e;
        sf_tape_reset(&J->vtape);
        J->vtape.no_grad = 1;
        if (sf_matchnet_forward(&J->vtape, &J->model.net, &v->sx, &v->sy, 1, &out) != SF_OK) return J->vtape.error;
        loss = sf_matchnet_loss(&J->vtape, &J->model.net, &v->sx, &v->sy, &out, &J->w, NULL);
        if (!loss) return J->vtape.error ? J->vtape.error : SF_ERR_INVALID;
        loss_sum += loss->data[0];
        sf_assoc_argmax(&out.xy[0], v->corr);
        if (sf_match_evaluate(J->ctx, &v->x, &v->y, v->corr, v->gt, NULL, NULL, &e, NULL) != SF_OK) return J->ctx->result;
        err_sum += e.mean_error;
        n++;
    }
    J->last_err = n ? err_sum / n : 0;
    /* logged with the trainer's "val_" prefix: val_total_loss, val_geodesic_error */
    sf_train_metric(metrics, "total_loss", n ? loss_sum / n : 0);
    sf_train_metric(metrics, "geodesic_error", J->last_err);
    *val_loss = J->select_error ? J->last_err : (n ? loss_sum / n : 0);
    return SF_OK;
}

static int mt_progress(void *user, const sf_train_progress *p)
{
    mt_job *J = (mt_job *)user;
    char note[160];
    if (p->event == SF_TRAIN_EVENT_VALIDATION) {
        J->last_val = p->val_loss;
        fprintf(stderr, "%sepoch %d (step %lld): validation %s %.4f%s (best %.4f), geodesic error %.4f\n", J->bar.tty ? "\r\033[K" : "",
                p->epoch, (long long)p->step, J->select_error ? "error" : "loss", p->val_loss, p->improved ? " *" : "",
                p->best_val_loss, J->last_err);
    }
    if (J->last_val >= 0) snprintf(note, sizeof note, "loss %.4f, val %.4f, error %.4f, %.2f pairs/s", p->loss, J->last_val, J->last_err, p->samples_per_s);
    else snprintf(note, sizeof note, "loss %.4f, %.2f pairs/s", p->loss, p->samples_per_s);
    if (p->total_steps > 0) J->bar.total = (double)p->total_steps;
    cli_progress_update(&J->bar, (double)p->step, note);
    return 0;
}

/* the class named in DIR/manifest.json ("class":"human") */
static int manifest_class(const char *dir, char *out, size_t cap)
{
    char path[1100], buf[4096];
    const char *p;
    size_t n = 0;
    FILE *f;
    snprintf(path, sizeof path, "%s/manifest.json", dir);
    f = fopen(path, "rb");
    if (!f) return 0;
    n = fread(buf, 1, sizeof buf - 1, f);
    fclose(f);
    buf[n] = 0;
    p = strstr(buf, "\"class\":\"");
    if (!p) return 0;
    p += 9;
    for (n = 0; p[n] && p[n] != '"' && n + 1 < cap; n++) out[n] = p[n];
    out[n] = 0;
    return n > 0;
}

static int class_index(mt_job *J, const char *name, const sf_mesh *ref)
{
    int c;
    for (c = 0; c < J->model.n_classes; c++) if (strcmp(J->model.class_name[c], name) == 0) return c;
    if (sf_match_model_add_class(J->ctx, &J->model, name, ref) != SF_OK) return -1;
    J->n_classes = J->model.n_classes;
    return J->model.n_classes - 1;
}

static int prepare_shape(mt_job *J, const sf_mesh *m, const float *transform, uint64_t seed, sf_match_shape *s)
{
    sf_match_shape_options so;
    int l;
    memset(&so, 0, sizeof so);
    so.n_levels = J->model.net.n_levels;
    for (l = 0; l < 3; l++) so.counts[l] = J->model.counts[l];
    so.seed = seed;
    so.transform = transform;
    return sf_match_shape_prepare(J->ctx, m, &so, s) == SF_OK;
}

/* Every shape of every pair of the directories (comma-separated). */
static int load_train(mt_job *J, const char *dirs)
{
    const char *s = dirs;
    while (*s) {
        char dir[1000], cname[32], path[1100];
        size_t len = strcspn(s, ",");
        int p, c = -1, k;
        if (len == 0 || len >= sizeof dir) { fprintf(stderr, "shapeflow: match train: bad --data list\n"); return 0; }
        memcpy(dir, s, len); dir[len] = 0;
        s += len + (s[len] == ',');
        if (!manifest_class(dir, cname, sizeof cname)) { fprintf(stderr, "shapeflow: match train: %s/manifest.json names no class (make it with `shapeflow match data`)\n", dir); return 0; }
        for (p = 0; ; p++) {
            for (k = 0; k < 2; k++) {
                sf_mesh m;
                snprintf(path, sizeof path, "%s/pair_%04d/%c.ply", dir, p, k ? 'y' : 'x');
                if (!match_file_exists(path)) snprintf(path, sizeof path, "%s/pair_%04d/%c.off", dir, p, k ? 'y' : 'x');
                if (!match_file_exists(path)) break;
                if (!match_load_mesh(J->ctx, path, &m)) { fail_ctx(J->ctx); return 0; }
                if (c < 0 && (c = class_index(J, cname, &m)) < 0) { sf_mesh_free(&m); fail_ctx(J->ctx); return 0; }
                if (J->n_shapes == J->cap_shapes) {
                    int cap = J->cap_shapes ? 2 * J->cap_shapes : 256;
                    sf_match_shape *ns = (sf_match_shape *)realloc(J->shapes, sizeof *ns * (size_t)cap);
                    int *nc = (int *)realloc(J->cls, sizeof *nc * (size_t)cap);
                    if (ns) J->shapes = ns;
                    if (nc) J->cls = nc;
                    if (!ns || !nc) { sf_mesh_free(&m); fprintf(stderr, "shapeflow: out of memory\n"); return 0; }
                    J->cap_shapes = cap;
                }
                if (!prepare_shape(J, &m, NULL, (uint64_t)J->n_shapes + 1, &J->shapes[J->n_shapes])) { sf_mesh_free(&m); fail_ctx(J->ctx); return 0; }
                sf_mesh_free(&m);
                J->cls[J->n_shapes++] = c;
                cli_progress_update(&J->bar, J->n_shapes, path);
            }
            if (k < 2) break;
        }
    }
    return J->n_shapes > 0;
}

/* Validation pairs, in the generator's frame as the training pairs are: the error chooses the
   weights, so it measures the networks alone (the pre-alignment, which the weights do not
   change, would add the noise of its flips; the test sets measure the whole pipeline). */
static int load_val(mt_job *J, const char *dirs, int max_pairs)
{
    const char *s = dirs;
    while (*s && J->n_val < max_pairs) {
        char dir[1000], path[1100];
        size_t len = strcspn(s, ",");
        int p;
        if (len == 0 || len >= sizeof dir) { fprintf(stderr, "shapeflow: match train: bad --val list\n"); return 0; }
        memcpy(dir, s, len); dir[len] = 0;
        s += len + (s[len] == ',');
        for (p = 0; J->n_val < max_pairs; p++) {
            mt_val *v = &J->val[J->n_val];
            memset(v, 0, sizeof *v);
            snprintf(path, sizeof path, "%s/pair_%04d/gt.txt", dir, p);
            if (!match_file_exists(path)) break;
            snprintf(path, sizeof path, "%s/pair_%04d/x.ply", dir, p);
            if (!match_load_mesh(J->ctx, path, &v->x)) { fail_ctx(J->ctx); return 0; }
            snprintf(path, sizeof path, "%s/pair_%04d/y.ply", dir, p);
            if (!match_load_mesh(J->ctx, path, &v->y)) { fail_ctx(J->ctx); return 0; }
            v->gt = (int32_t *)malloc(sizeof(int32_t) * (size_t)v->x.n_vertices);
            v->corr = (int32_t *)malloc(sizeof(int32_t) * (size_t)v->x.n_vertices);
            snprintf(path, sizeof path, "%s/pair_%04d/gt.txt", dir, p);
            if (!v->gt || !v->corr || sf_correspondence_load(J->ctx, path, v->x.n_vertices, v->y.n_vertices, 1, v->gt) != SF_OK) { fail_ctx(J->ctx); return 0; }
            if (!prepare_shape(J, &v->x, NULL, 1, &v->sx) || !prepare_shape(J, &v->y, NULL, 1, &v->sy)) { fail_ctx(J->ctx); return 0; }
            J->n_val++;
        }
    }
    return 1;
}

static int parse_widths(const char *s, int *w)
{
    int k;
    char *end;
    for (k = 0; k < 5; k++) {
        long v = strtol(s, &end, 10);
        if (end == s || v < 1 || v > 4096) return 0;
        w[k] = (int)v;
        s = end;
        if (k < 4) { if (*s != ',') return 0; s++; }
    }
    return *s == 0;
}

int cmd_match_train(int argc, char **argv)
{
    const char *data = NULL, *val = NULL, *out = NULL;
    int epochs = 0, resume = 0, threads = 2, val_pairs = 16, half = 0, no_recon = 0, i, c, l, rc = EXIT_FAILED, trainer_ok = 0, ckpt_every = 100;
    long long max_steps = 0;
    double minutes = 0, t_start = now_seconds();
    float lr_scale = 1;
    uint64_t seed = 1;
    char last_path[1100], best_path[1100], log_path[1100], cmdline[1024];
    sf_matchnet_options no;
    sf_context ctx;
    sf_thread_pool *pool = NULL;
    sf_trainer tr;
    sf_trainer_options o;
    mt_job J;
    memset(&no, 0, sizeof no);
    memset(&J, 0, sizeof J);
    J.augment = 10;
    J.last_val = -1;
    if (argc >= 3 && is_help(argv[2])) { fputs(train_help, stdout); return EXIT_OK; }
    for (i = 2; i < argc; i++) {
        const char *a = argv[i], *v = i + 1 < argc ? argv[i + 1] : NULL;
        if (strcmp(a, "--data") == 0 && v) { data = v; i++; }
        else if (strcmp(a, "--val") == 0 && v) { val = v; i++; }
        else if (strcmp(a, "-o") == 0 && v) { out = v; i++; }
        else if (strcmp(a, "--epochs") == 0 && v) { if ((epochs = parse_count(v)) < 1) return usage_error("match train: bad --epochs '%s'", v); i++; }
        else if (strcmp(a, "--steps") == 0 && v) { if ((max_steps = atoll(v)) < 1) return usage_error("match train: bad --steps '%s'", v); i++; }
        else if (strcmp(a, "--minutes") == 0 && v) { if (!((minutes = atof(v)) > 0)) return usage_error("match train: bad --minutes '%s'", v); i++; }
        else if (strcmp(a, "--threads") == 0 && v) { if ((threads = parse_count(v)) < 1 || threads > 256) return usage_error("match train: bad --threads '%s'", v); i++; }
        else if (strcmp(a, "--seed") == 0 && v) { seed = strtoull(v, NULL, 10); i++; }
        else if (strcmp(a, "--levels") == 0 && v) { no.n_levels = atoi(v); if (no.n_levels < 1 || no.n_levels > 4) return usage_error("match train: --levels is 1 to 4, not '%s'", v); i++; }
        else if (strcmp(a, "--widths") == 0 && v) { if (!parse_widths(v, no.widths)) return usage_error("match train: --widths needs five positive integers, not '%s'", v); i++; }
        else if (strcmp(a, "--rotation") == 0 && v) {
            if (strcmp(v, "6d") == 0) no.rotation = SF_ROTATION_6D;
            else if (strcmp(v, "axis-angle") == 0) no.rotation = SF_ROTATION_AXIS_ANGLE;
            else return usage_error("match train: --rotation is 6d or axis-angle, not '%s'", v);
            i++;
        }
        else if (strcmp(a, "--no-deformation") == 0) no.no_deformation = 1;
        else if (strcmp(a, "--no-reconstruction") == 0) no_recon = 1;
        else if (strcmp(a, "--augment") == 0 && v) { J.augment = (float)atof(v); if (J.augment < 0 || J.augment > 180) return usage_error("match train: bad --augment '%s'", v); i++; }
        else if (strcmp(a, "--select") == 0 && v) {
            if (strcmp(v, "loss") == 0) J.select_error = 0; else if (strcmp(v, "error") == 0) J.select_error = 1;
            else return usage_error("match train: --select is loss or error, not '%s'", v);
            i++;
        }
        else if (strcmp(a, "--lr") == 0 && v) { lr_scale = (float)(atof(v) / 1e-3); if (!(lr_scale > 0) || lr_scale > 100) return usage_error("match train: bad --lr '%s'", v); i++; }
        else if (strcmp(a, "--val-pairs") == 0 && v) { if ((val_pairs = parse_count(v)) < 1 || val_pairs > MT_MAX_VAL) return usage_error("match train: bad --val-pairs '%s' (1 to 64)", v); i++; }
        else if (strcmp(a, "--float16") == 0) half = 1;
        else if (strcmp(a, "--checkpoint-every") == 0 && v) { if ((ckpt_every = parse_count(v)) < 1) return usage_error("match train: bad --checkpoint-every '%s'", v); i++; }
        else if (strcmp(a, "--resume") == 0) resume = 1;
        else return usage_error("match train: unknown option '%s' (see shapeflow match train --help)", a);
    }
    if (!data || !out) return usage_error("match train: needs --data DIR and -o MODEL.safetensors%s", "");
    if (!epochs && !max_steps && !(minutes > 0)) return usage_error("match train: needs a budget: --epochs, --steps or --minutes%s", "");
    {
        size_t n = strlen(out);
        if (n > 1000) return usage_error("match train: output path too long%s", "");
        if (n > 12 && strcmp(out + n - 12, ".safetensors") == 0) n -= 12;
        snprintf(last_path, sizeof last_path, "%.*s.last.safetensors", (int)n, out);
        snprintf(best_path, sizeof best_path, "%.*s.best.safetensors", (int)n, out);
        snprintf(log_path, sizeof log_path, "%.*s.log.jsonl", (int)n, out);
    }
    if (!resume && match_file_exists(last_path)) {
        fprintf(stderr, "shapeflow: match train: %s exists: pass --resume to continue that run, or remove it\n", last_path);
        return EXIT_FAILED;
    }
    cmdline[0] = 0;
    for (i = 0; i < argc; i++) {
        size_t used = strlen(cmdline);
        snprintf(cmdline + used, sizeof cmdline - used, "%s%s", i ? " " : "shapeflow ", argv[i + (i == 0)] ? (i ? argv[i] : argv[0]) : "");
    }
    memset(&ctx, 0, sizeof ctx);
    pool = match_attach_threads(&ctx, threads);
    J.ctx = &ctx;
    no.seed = seed;
    if (sf_match_model_init(&ctx, &J.model, &no, NULL) != SF_OK) { rc = fail_ctx(&ctx); goto done; }
    if (no_recon) for (l = 0; l < 4; l++) J.w.reconstruction[l] = -1;
    cli_progress_start(&J.bar, "match train: shapes", 0, "shapes");
    if (!load_train(&J, data)) goto done;
    cli_progress_end(&J.bar, J.n_shapes, "prepared");
    for (c = 0; c < J.n_classes; c++) {
        int k = 0;
        J.members[c] = (int *)malloc(sizeof(int) * (size_t)J.n_shapes);
        if (!J.members[c]) { fprintf(stderr, "shapeflow: out of memory\n"); goto done; }
        for (i = 0; i < J.n_shapes; i++) if (J.cls[i] == c) J.members[c][k++] = i;
        J.class_count[c] = k;
    }
    if (J.n_shapes < 2) { fprintf(stderr, "shapeflow: match train: %d shapes: a pair needs two\n", J.n_shapes); goto done; }
    if (val && !load_val(&J, val, val_pairs)) goto done;
    sf_tape_init(&J.vtape, &ctx);
    memset(&o, 0, sizeof o);
    o.params = &J.model.net.params;
    o.batch = mt_batch;
    o.loss = mt_loss;
    o.validate = J.n_val ? mt_validate : NULL;
    o.progress = mt_progress;
    o.user = &J;
    o.steps_per_epoch = J.n_shapes / 2;
    o.max_epochs = epochs;
    o.max_steps = max_steps;
    o.max_minutes = minutes;
    o.adam.lr = 1e-3f * lr_scale;
    o.clip_norm = 1.0f;
    sf_lr_schedule_add(&ctx, &o.schedule, 0, 1e-3f * lr_scale);
    sf_lr_schedule_add(&ctx, &o.schedule, 1, 5e-4f * lr_scale);
    sf_lr_schedule_add(&ctx, &o.schedule, 10, 2.5e-4f * lr_scale);
    o.checkpoint_path = last_path;
    o.best_path = best_path;
    o.checkpoint_every = ckpt_every;
    o.resume = resume;
    o.stop = cli_catch_stop();
    o.seed = seed;
    J.log = fopen(log_path, resume ? "a" : "w");
    if (!J.log) { fprintf(stderr, "shapeflow: match train: cannot write %s: %s\n", log_path, strerror(errno)); goto done; }
    o.log = cli_log_write;
    o.log_user = J.log;
    if (sf_trainer_init(&ctx, &tr, &o) != SF_OK) { rc = fail_ctx(&ctx); goto done; }
    trainer_ok = 1;
    fprintf(stderr, "match train: %lu parameters, %d shapes of %d class%s, %d validation pairs, %d steps an epoch, %d levels%s%s%s\n",
            (unsigned long)sf_params_num_values(&J.model.net.params), J.n_shapes, J.n_classes, J.n_classes == 1 ? "" : "es", J.n_val,
            o.steps_per_epoch, J.model.net.n_levels, no.no_deformation ? ", no deformation" : "", no_recon ? ", no reconstruction loss" : "",
            tr.resumed ? " (resumed)" : "");
    cli_progress_start(&J.bar, "match train", max_steps > 0 ? (double)max_steps : epochs > 0 ? (double)epochs * o.steps_per_epoch : 0, "steps");
    if (sf_trainer_run(&tr) != SF_OK) { cli_progress_end(&J.bar, (double)tr.step, "failed"); rc = fail_ctx(&ctx); goto done; }
    {
        char best_step[32], val_s[32], err_s[32], secs[32], seed_s[32], aug_s[32];
        const char *extra[20];
        int ne = 0;
        cli_progress_end(&J.bar, (double)tr.step, sf_train_stop_name(tr.stop_reason));
        if (match_file_exists(best_path) && sf_checkpoint_load(&ctx, best_path, &J.model.net.params, NULL) != SF_OK) { rc = fail_ctx(&ctx); goto done; }
        J.model.steps = tr.step;
        snprintf(best_step, sizeof best_step, "%lld", (long long)tr.best_step);
        snprintf(val_s, sizeof val_s, "%.6g", tr.best_val);
        snprintf(err_s, sizeof err_s, "%.6g", J.last_err);
        snprintf(secs, sizeof secs, "%.1f", tr.elapsed);
        snprintf(seed_s, sizeof seed_s, "%llu", (unsigned long long)seed);
        snprintf(aug_s, sizeof aug_s, "%g", (double)J.augment);
        extra[ne++] = "best_step"; extra[ne++] = best_step;
        extra[ne++] = J.select_error ? "best_val_error" : "best_val_loss"; extra[ne++] = val_s;
        extra[ne++] = "train_seconds"; extra[ne++] = secs;
        extra[ne++] = "seed"; extra[ne++] = seed_s;
        extra[ne++] = "augment_degrees"; extra[ne++] = aug_s;
        extra[ne++] = "reconstruction"; extra[ne++] = no_recon ? "off" : "on";
        extra[ne++] = "command"; extra[ne++] = cmdline;
        extra[ne++] = "data"; extra[ne++] = data;
        if (sf_match_model_save(&ctx, out, &J.model, half, extra, ne / 2) != SF_OK) { rc = fail_ctx(&ctx); goto done; }
        if (tr.stop_reason != SF_TRAIN_STOP_REQUESTED) remove(best_path);
        fprintf(stderr, "match train: %s: %lld steps (%s), best validation %.4f at step %lld, %.1f s training, %.1f s in all\n", out,
                (long long)tr.step, sf_train_stop_name(tr.stop_reason), tr.best_val, (long long)tr.best_step, tr.elapsed, now_seconds() - t_start);
        if (tr.stop_reason == SF_TRAIN_STOP_REQUESTED) fprintf(stderr, "match train: stopped; --resume continues from %s\n", last_path);
    }
    rc = tr.stop_reason == SF_TRAIN_STOP_REQUESTED ? EXIT_FAILED : EXIT_OK;
done:
    if (trainer_ok) sf_trainer_release(&tr);
    if (J.log) fclose(J.log);
    sf_tape_release(&J.vtape);
    for (i = 0; i < J.n_shapes; i++) sf_match_shape_free(&J.shapes[i]);
    free(J.shapes); free(J.cls);
    for (c = 0; c < SF_MATCH_MAX_CLASSES; c++) free(J.members[c]);
    for (i = 0; i < J.n_val; i++) {
        sf_mesh_free(&J.val[i].x); sf_mesh_free(&J.val[i].y);
        sf_match_shape_free(&J.val[i].sx); sf_match_shape_free(&J.val[i].sy);
        free(J.val[i].gt); free(J.val[i].corr);
    }
    sf_match_model_free(&J.model);
    sf_thread_pool_destroy(pool);
    sf_context_release(&ctx);
    return rc;
}

/* --- shapeflow match export / match bench: the speed peer's input and our side of the race ------- */
static int file_write_fn(void *user, const void *data, size_t size) { return fwrite(data, 1, size, (FILE *)user) != size; }

/* X Y [--model M] [--dense] : the prepared pair (no pre-alignment: files in one frame) and a network */
static int load_pair_and_net(sf_context *ctx, int argc, char **argv, sf_match_model *model, sf_match_shape *sx, sf_match_shape *sy,
                             int *steps, int *threads, const char **out)
{
    const char *xp = NULL, *yp = NULL, *mp = NULL;
    int dense = 0, i, l;
    sf_mesh x, y;
    sf_match_shape_options so;
    for (i = 2; i < argc; i++) {
        if (strcmp(argv[i], "--model") == 0 && i + 1 < argc) mp = argv[++i];
        else if (strcmp(argv[i], "--dense") == 0) dense = 1;
        else if (strcmp(argv[i], "--steps") == 0 && i + 1 < argc) *steps = atoi(argv[++i]);
        else if (strcmp(argv[i], "--threads") == 0 && i + 1 < argc) *threads = atoi(argv[++i]);
        else if (strcmp(argv[i], "-o") == 0 && i + 1 < argc) *out = argv[++i];
        else if (argv[i][0] == '-') { usage_error("match: unknown option '%s'", argv[i]); return 0; }
        else if (!xp) xp = argv[i];
        else if (!yp) yp = argv[i];
    }
    if (!xp || !yp) { usage_error("match export/bench: X and Y meshes are required%s", ""); return 0; }
    if (mp) { if (sf_match_model_load(ctx, mp, 1, model) != SF_OK) { fail_ctx(ctx); return 0; } }
    else if (sf_match_model_init(ctx, model, NULL, NULL) != SF_OK) { fail_ctx(ctx); return 0; }
    if (dense) model->net.o.topk = -1;
    if (!match_load_mesh(ctx, xp, &x) || !match_load_mesh(ctx, yp, &y)) { fail_ctx(ctx); return 0; }
    memset(&so, 0, sizeof so);
    so.n_levels = model->net.n_levels;
    for (l = 0; l < 3; l++) so.counts[l] = model->counts[l];
    so.seed = 1;
    i = sf_match_shape_prepare(ctx, &x, &so, sx) == SF_OK && sf_match_shape_prepare(ctx, &y, &so, sy) == SF_OK;
    sf_mesh_free(&x); sf_mesh_free(&y);
    if (!i) { fail_ctx(ctx); return 0; }
    return 1;
}

int cmd_match_export(int argc, char **argv)
{
    sf_context ctx;
    sf_match_model model;
    sf_match_shape sx, sy;
    const char *out = NULL;
    int steps = 0, threads = 2, rc = EXIT_FAILED;
    FILE *f;
    memset(&ctx, 0, sizeof ctx); memset(&model, 0, sizeof model); memset(&sx, 0, sizeof sx); memset(&sy, 0, sizeof sy);
    if (!load_pair_and_net(&ctx, argc, argv, &model, &sx, &sy, &steps, &threads, &out)) goto done;
    if (!out) { rc = usage_error("match export: -o PAIR.safetensors is required%s", ""); goto done; }
    f = fopen(out, "wb");
    if (!f) { fprintf(stderr, "shapeflow: cannot write %s\n", out); goto done; }
    if (sf_match_pair_export_to_func(&ctx, &model.net, &sx, &sy, file_write_fn, f) != SF_OK) { fclose(f); fail_ctx(&ctx); goto done; }
    if (fclose(f) != 0) { fprintf(stderr, "shapeflow: cannot write %s\n", out); goto done; }
    rc = EXIT_OK;
done:
    sf_match_shape_free(&sx); sf_match_shape_free(&sy); sf_match_model_free(&model);
    sf_context_release(&ctx);
    return rc;
}

static long peak_rss_kb(void)
{
    char buf[4096];
    const char *p;
    long kb = -1;
    FILE *f = fopen("/proc/self/status", "r");
    size_t n;
    if (!f) return -1;
    n = fread(buf, 1, sizeof buf - 1, f);
    fclose(f);
    buf[n] = 0;
    p = strstr(buf, "VmHWM:");
    if (p) kb = atol(p + 6);
    return kb;
}

/* training steps (forward, both losses' backward, clipping, Adam) on one pair: median seconds */
int cmd_match_bench(int argc, char **argv)
{
    sf_context ctx;
    sf_match_model model;
    sf_match_shape sx, sy;
    sf_optimizer opt;
    sf_adam_options ao;
    sf_tape t;
    struct sf_thread_pool *pool;
    const char *out = NULL;
    int steps = 5, threads = 1, rc = EXIT_FAILED, i, j;
    double times[64], sorted[64], loss = 0;
    memset(&ctx, 0, sizeof ctx); memset(&model, 0, sizeof model); memset(&sx, 0, sizeof sx); memset(&sy, 0, sizeof sy);
    for (i = 2; i < argc; i++) if (strcmp(argv[i], "--threads") == 0 && i + 1 < argc) threads = atoi(argv[i + 1]);
    pool = match_attach_threads(&ctx, threads);
    if (!load_pair_and_net(&ctx, argc, argv, &model, &sx, &sy, &steps, &threads, &out)) goto done;
    if (steps < 2 || steps > 64) { rc = usage_error("match bench: --steps 2 to 64%s", ""); goto done; }
    memset(&ao, 0, sizeof ao);
    ao.lr = 1e-4f;
    if (sf_optimizer_init_adam(&ctx, &opt, &model.net.params, &ao) != SF_OK) { fail_ctx(&ctx); goto done; }
    sf_tape_init(&t, &ctx);
    for (i = 0; i < steps; i++) {
        double t0 = now_seconds();
        sf_tensor *l;
        sf_tape_reset(&t);
        sf_params_clear_grad(&model.net.params);
        l = sf_match_pair_loss(&t, &model.net, &sx, &sy, NULL, 0, 0, NULL);
        if (!l || sf_backward(&t, l) != SF_OK) { fail_ctx(&ctx); sf_tape_release(&t); sf_optimizer_release(&opt); goto done; }
        sf_clip_grad_norm(&model.net.params, 1.0f);
        sf_optimizer_step(&opt);
        times[i] = now_seconds() - t0;
        loss = l->data[0];
    }
    for (i = 1; i < steps; i++) {   /* the first step pays for fresh pages: left out of the median */
        double v = times[i];
        for (j = i - 1; j > 0 && sorted[j - 1] > v; j--) sorted[j] = sorted[j - 1];
        sorted[j] = v;
    }   /* sorted[0 .. steps-2] */
    printf("{\"peer\":\"shapeflow\",\"threads\":%d,\"vertices\":[%d,%d],\"params\":%lu,\"level0\":\"%s\",\"step_seconds_median\":%.4f,"
           "\"first_step_seconds\":%.4f,\"tape_peak_mb\":%.1f,\"max_rss_mb\":%.1f,\"loss\":%.6g}\n",
           threads, sx.n_vertices, sy.n_vertices, (unsigned long)sf_params_num_values(&model.net.params),
           model.net.o.topk < 0 ? "dense" : "sparse", sorted[(steps - 2) / 2], times[0],
           t.arena.peak / 1048576.0, peak_rss_kb() / 1024.0, loss);
    sf_tape_release(&t);
    sf_optimizer_release(&opt);
    rc = EXIT_OK;
done:
    sf_match_shape_free(&sx); sf_match_shape_free(&sy); sf_match_model_free(&model);
    sf_thread_pool_destroy(pool);
    sf_context_release(&ctx);
    return rc;
}
