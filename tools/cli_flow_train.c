/* shapeflow flow train | flow info: training the deformation-flow networks on the flow dataset. */
#define _POSIX_C_SOURCE 200809L
#define SF_THREADS   /* the pool's declarations (its code: the implementation, tools/shapeflow.c or build/obj/shapeflow.o) */
#include "cli.h"
#include <errno.h>
#include <math.h>
#include <stdlib.h>
#include <string.h>
#include <sys/stat.h>
#include <unistd.h>

static const char *flow_train_help =
    "usage: shapeflow flow train --arch F1-16|F2-16|F1-32|F2-32|S1-32|S2-32 --data DIR --category C\n"
    "                            [--types mesh,points,scan] [--epochs N | --minutes M | --steps N]\n"
    "                            [--batch 8] [--lr 2e-4] [--he-init] [--zero-output] [--seed S] [--threads T]\n"
    "                            [--val-every N] [--val-samples N] [--checkpoint-every N] [--clip-norm C] [--warmup N] [--cosine] [--point-loss] [--beta1 B] [--bn-momentum M]\n"
    "                            [--finetune-from MODEL] [--resume] -o MODEL.safetensors\n"
    "\n"
    "Trains a network on the training shards of one category of a flow dataset (shapeflow flow data):\n"
    "Adam (beta1 0.5, beta2 0.999), lr 2e-4 (fine-tuning: 1e-6), the paper's N(0, 0.015) weights\n"
    "(--he-init: He; --zero-output: the prediction layers start at zero, the identity), BatchNorm. The flow networks learn the dense Euclidean loss against the fitted\n"
    "flows; the synthesis networks S1/S2 the occupancy of the deformed shape (binary cross-entropy).\n"
    "Validation on the dataset's validation shards (10% of the training shapes, never augmented):\n"
    "the mean error of the evaluation points (flows; cube edges x 10^-2) or the loss (synthesis),\n"
    "every N steps and at the end; the best model by it is what MODEL holds, with its metadata\n"
    "(shapeflow flow info MODEL). Next to MODEL: MODEL-BASE.last.ckpt (the last state, for --resume),\n"
    "MODEL-BASE.best.ckpt (removed when the run ends) and MODEL-BASE.log.jsonl (shapeflow plot draws it).\n"
    "Ctrl-C stops at the next step with the state saved; --resume continues exactly.\n"
    "  --batch B          global batch (default 8), split over the MPI ranks of shapeflow-mpi\n"
    "  --types            input types to train on (default: all in the dataset)\n"
    "  --finetune-from M  start from model M (its architecture; lr 1e-6 unless --lr)\n"
    "  --val-every N      steps between validations (default 250)\n"
    "  --val-samples N    validation samples used (default 240, spread over the shards)\n"
    "  --checkpoint-every N  steps between saves of the last state (default 100)\n"
    "  --clip-norm C      clip the global gradient norm to C (default none): Adam's step is\n"
    "                     m / sqrt(v), so a gradient far above its running scale takes a huge step\n"
    "  --warmup N         the learning rate rises linearly over the first N steps (default 0): Adam's\n"
    "                     first steps move every weight by about lr, coherently in a layer\n"
    "  --point-loss       learn the flow by where it moves the sample's points (FFD with the predicted\n"
    "                     lattice against their true places, the tables' measure squared), not by the\n"
    "                     paper's dense loss on the lattice (flow networks; augmented copies have no\n"
    "                     points and add nothing)\n"
    "  --beta1 B          Adam's first-moment decay (default the paper's 0.5)\n"
    "  --bn-momentum M    the weight of each batch in BatchNorm's running statistics (default 0.1,\n"
    "                     PyTorch's; smaller: the statistics average more batches)\n"
    "  --cosine           the learning rate falls as (1 + cos(pi p)) / 2 to 0 at the end of the budget,\n"
    "                     p the fraction of it spent (steps, epochs or minutes): a short run ends at a\n"
    "                     low rate instead of at Adam's noise floor at the full one\n";

static const char *flow_info_help =
    "usage: shapeflow flow info MODEL.safetensors [--json]\n"
    "\n"
    "A flow model's metadata: architecture, resolution, category and its attributes in intention\n"
    "order, basis, cube and convention, input types, steps trained, dataset, and its parameters.\n";


/* --- the dataset as training reads it ----------------------------------------------------------- */
static int file_exists(const char *path) { struct stat st; return stat(path, &st) == 0; }

void flow_set_free(flow_set *s)
{
    int i;
    for (i = 0; i < s->n_shards; i++) sf_flow_shard_free(&s->shards[i]);
    free(s->shards);
    free(s->sample);
    free(s->target_of);
    memset(s, 0, sizeof *s);
}

/* The mesh-type unaugmented sample of (shape, attribute, level) in the same shard: its occupancy
   is the whole shape at that level, the synthesis target. */
static void link_targets(flow_set *s, int sh_i, int first)
{
    const sf_flow_shard *sh = &s->shards[sh_i];
    int q, j;
    (void)first;
    for (q = 0; q < sh->n; q++) {
        const int32_t *a = sh->info + 7 * (size_t)q;
        int level = a[3] + a[4], found = -1;
        for (j = 0; j < sh->n && found < 0; j++) {
            const int32_t *b = sh->info + 7 * (size_t)j;
            if (b[1] == a[1] && b[2] == a[2] && b[3] == level && b[5] == SF_FLOW_DATA_MESH && b[6] == SF_FLOW_AUG_NONE) found = j;
        }
        s->target_of[s->shard_first[sh_i] + q] = found;
    }
}

int flow_set_load(sf_context *ctx, flow_set *s, const char *dir, const char *category, const char *split, int types,
                  int unaugmented_only, int want_targets)
{
    char path[1200];
    int k, total = 0;
    memset(s, 0, sizeof *s);
    for (k = 0;; k++) {
        sf_flow_shard *ns;
        snprintf(path, sizeof path, "%s/%s/%s-%04d.safetensors", dir, category, split, k);
        if (!file_exists(path)) break;
        if (k >= FLOW_SET_MAX_SHARDS) { fprintf(stderr, "shapeflow: more than %d %s shards in %s/%s\n", FLOW_SET_MAX_SHARDS, split, dir, category); flow_set_free(s); return 0; }
        ns = (sf_flow_shard *)realloc(s->shards, sizeof(sf_flow_shard) * (size_t)(k + 1));
        if (!ns) { fprintf(stderr, "shapeflow: out of memory\n"); flow_set_free(s); return 0; }
        s->shards = ns;
        if (sf_flow_shard_load(ctx, path, &s->shards[k]) != SF_OK) { fprintf(stderr, "shapeflow: %s\n", ctx->message); flow_set_free(s); return 0; }
        s->n_shards = k + 1;
        if (k == 0) { s->res = s->shards[0].res; s->basis = s->shards[0].basis; s->cube = s->shards[0].cube; s->category = s->shards[0].category; }
        else if (s->shards[k].res != s->res || s->shards[k].basis != s->basis) {
            fprintf(stderr, "shapeflow: %s: res %d / basis %s, the first shard res %d / %s\n", path, s->shards[k].res,
                    sf_ffd_basis_name(s->shards[k].basis), s->res, sf_ffd_basis_name(s->basis));
            flow_set_free(s); return 0;
        }
        s->shard_first[k] = total;
        total += s->shards[k].n;
    }
    if (s->n_shards == 0) { fprintf(stderr, "shapeflow: no %s shards in %s/%s (make them with shapeflow flow data)\n", split, dir, category); return 0; }
    s->sample = (flow_ref *)malloc(sizeof(flow_ref) * (size_t)total);
    s->target_of = (int32_t *)malloc(sizeof(int32_t) * (size_t)total);
    if (!s->sample || !s->target_of) { fprintf(stderr, "shapeflow: out of memory\n"); flow_set_free(s); return 0; }
    for (k = 0; k < s->n_shards; k++) {
        const sf_flow_shard *sh = &s->shards[k];
        int q;
        if (want_targets) link_targets(s, k, s->shard_first[k]);
        for (q = 0; q < sh->n; q++) {
            const int32_t *inf = sh->info + 7 * (size_t)q;
            if (!(types & (1 << inf[5]))) continue;
            if (unaugmented_only && inf[6] != SF_FLOW_AUG_NONE) continue;
            if (want_targets && s->target_of[s->shard_first[k] + q] < 0) continue;
            s->sample[s->n].shard = k;
            s->sample[s->n].index = q;
            s->n++;
            s->types_seen |= 1 << inf[5];
        }
    }
    if (s->n == 0) { fprintf(stderr, "shapeflow: no %s samples of the requested types in %s/%s\n", split, dir, category); flow_set_free(s); return 0; }
    return 1;
}

/* Sample r as a network sees it; target: flow (3, R^3), or for synthesis the occupancy of the
   deformed whole shape, moved like the input. */
int flow_set_sample(sf_context *ctx, const flow_set *s, const flow_ref *r, int synthesis, float *vox, float *intention,
                    float *target, float *scratch)
{
    const sf_flow_shard *sh = &s->shards[r->shard];
    if (sf_flow_shard_sample(ctx, sh, r->index, vox, intention, synthesis ? NULL : target) != SF_OK) return 0;
    if (synthesis && target) {
        int t = s->target_of[s->shard_first[r->shard] + r->index];
        const int32_t *tr = sh->transform + 4 * (size_t)r->index;
        if (t < 0 || sf_flow_shard_sample(ctx, sh, t, scratch, NULL, NULL) != SF_OK) return 0;
        if (tr[0] || tr[1] || tr[2] || tr[3]) {
            int shift[3];
            shift[0] = tr[1]; shift[1] = tr[2]; shift[2] = tr[3];
            sf_grid_move(s->res, 1, scratch, tr[0], shift, target);
        } else memcpy(target, scratch, sizeof(float) * (size_t)s->res * s->res * s->res);
    }
    return 1;
}

int read_text_file(const char *path, char *buf, size_t cap)
{
    FILE *f = fopen(path, "rb");
    size_t n;
    buf[0] = 0;
    if (!f) return 0;
    n = fread(buf, 1, cap - 1, f);
    fclose(f);
    buf[n] = 0;
    while (n > 0 && (buf[n - 1] == '\n' || buf[n - 1] == '\r')) buf[--n] = 0;
    return 1;
}

/* --- training ------------------------------------------------------------------------------------ */
typedef struct train_job {
    sf_context *ctx;
    sf_flow_model model;
    flow_set train, val;
    int synthesis, batch, micro, n_val;
    int32_t *perm;
    int perm_epoch;
    uint64_t seed;
    sf_tensor *vox, *intent, *target;
    float *scratch, *moved, *chw;
    sf_flownet_output out;
    sf_flow_field field;
    cli_progress bar;
    FILE *log;
    double last_val;
    int64_t last_step;
    /* --point-loss: the batch's evaluation points with their FFD stencils */
    int point_loss, max_points;
    int32_t *pt_offset, *pt_idx;
    float *pt_w, *pt_target;
} train_job;

/* The stencils and wanted displacements (in the network's unit) of sample j's evaluation points;
   a sample without them (an augmented copy) adds none. */
static void batch_points(train_job *J, int j, const flow_ref *r)
{
    const sf_flow_shard *sh = &J->train.shards[r->shard];
    int64_t e0 = sh->eval_offset[r->index], e1 = sh->eval_offset[r->index + 1], e;
    int at = J->pt_offset[j], k, c;
    float inv = 1.0f / J->model.flow_unit;
    if (e1 - e0 > J->max_points) e1 = e0 + J->max_points;
    for (e = e0; e < e1; e++, at++) {
        int32_t *ix = J->pt_idx + 64 * (size_t)at;
        float *w = J->pt_w + 64 * (size_t)at;
        sf_ffd_weights(&J->field, sh->eval_src + 3 * e, ix, w);
        for (k = 0; k < 64; k++) if (ix[k] < 0) { ix[k] = 0; w[k] = 0.0f; }   /* a ghost vertex: no displacement */
        for (c = 0; c < 3; c++) J->pt_target[3 * (size_t)at + c] = (sh->eval_dst[3 * e + c] - sh->eval_src[3 * e + c]) * inv;
    }
    J->pt_offset[j + 1] = at;
}

static sf_result train_batch(void *user, sf_context *ctx, const sf_train_batch *b)
{
    train_job *J = (train_job *)user;
    size_t nv = (size_t)J->train.res * J->train.res * J->train.res;
    int j, C = J->synthesis ? 1 : 3;
    if (J->perm_epoch != b->epoch) { sf_train_permutation(J->seed, b->epoch, J->train.n, J->perm); J->perm_epoch = b->epoch; }
    for (j = 0; j < J->micro; j++) {
        int64_t pos = (int64_t)b->index * J->batch + (int64_t)b->shard * J->micro + j;
        const flow_ref *r = &J->train.sample[J->perm[pos % J->train.n]];
        if (!flow_set_sample(ctx, &J->train, r, J->synthesis, J->vox->data + nv * j, J->intent->data + SF_FLOW_ATTRIBUTES * j,
                             J->target->data + (size_t)C * nv * j, J->scratch))
            return ctx->result != SF_OK ? ctx->result : sf_error(ctx, SF_ERR_FORMAT, "flow train: a sample without its synthesis target");
        if (J->point_loss) batch_points(J, j, r);
    }
    if (!J->synthesis && J->model.flow_unit != 1.0f) {   /* the network learns the flow in its unit (voxels) */
        size_t q;
        float inv = 1.0f / J->model.flow_unit;
        for (q = 0; q < J->target->size; q++) J->target->data[q] *= inv;
    }
    return SF_OK;
}

static sf_tensor *train_loss(void *user, sf_tape *t, const sf_train_batch *b, sf_train_metrics *m)
{
    train_job *J = (train_job *)user;
    (void)b; (void)m;
    if (sf_flownet_forward(t, &J->model.net, J->vox, J->intent, 1, &J->out) != SF_OK) return NULL;
    if (J->point_loss) {
        sf_flow_points pts;
        pts.n_samples = J->micro; pts.offset = J->pt_offset; pts.idx = J->pt_idx; pts.w = J->pt_w; pts.target = J->pt_target;
        return sf_flow_point_loss(t, J->out.out, &pts);
    }
    return sf_flownet_loss(t, &J->model.net, &J->out, J->target);
}


/* Mean distance of the evaluation points, moved by a flow in the network's layout, to their true
   places, in cube edges x 10^-2 (the tables' unit). */
double flow_point_error(sf_context *ctx, const sf_flow_shard *sh, int q, sf_flow_field *field, const float *chw, float *moved)
{
    int64_t e0 = sh->eval_offset[q], e1 = sh->eval_offset[q + 1], k;
    const float *dst = sh->eval_dst + 3 * e0;
    double sum = 0, edge = sh->cube.hi[0] - sh->cube.lo[0];
    if (e1 <= e0) return -1;
    if (chw) {
        sf_flow_field_from_channels(field, chw);
        if (sf_ffd_apply(ctx, field, sh->eval_src + 3 * e0, (int)(e1 - e0), moved) != SF_OK) return -1;
    } else memcpy(moved, sh->eval_src + 3 * e0, sizeof(float) * 3 * (size_t)(e1 - e0));
    for (k = 0; k < e1 - e0; k++) {
        double dx = moved[3 * k] - dst[3 * k], dy = moved[3 * k + 1] - dst[3 * k + 1], dz = moved[3 * k + 2] - dst[3 * k + 2];
        sum += sqrt(dx * dx + dy * dy + dz * dz);
    }
    return sum / (double)(e1 - e0) * 100.0 / edge;
}

static sf_result train_validate(void *user, sf_tape *t, const sf_train_batch *b, double *val_loss, sf_train_metrics *m)
{
    train_job *J = (train_job *)user;
    sf_context *ctx = J->ctx;
    size_t nv = (size_t)J->val.res * J->val.res * J->val.res;
    int C = J->synthesis ? 1 : 3, i0, i1, i, j, count = 0;
    double sum = 0;
    i0 = (int)((int64_t)J->n_val * b->shard / b->n_shards);
    i1 = (int)((int64_t)J->n_val * (b->shard + 1) / b->n_shards);
    for (i = i0; i < i1; i += J->micro) {
        int nb = i1 - i < J->micro ? i1 - i : J->micro, sv[5], si[2];
        sf_tensor *vox, *intent, *target = NULL, *loss;
        sf_flownet_output out;
        sf_tape_reset(t);
        sv[0] = nb; sv[1] = 1; sv[2] = sv[3] = sv[4] = J->val.res;
        si[0] = nb; si[1] = SF_FLOW_ATTRIBUTES;
        vox = sf_tape_tensor(t, 5, sv);
        intent = sf_tape_tensor(t, 2, si);
        sv[1] = C;
        target = sf_tape_tensor(t, 5, sv);
        if (!vox || !intent || !target) return ctx->result;
        for (j = 0; j < nb; j++) {
            /* the n_val samples spread evenly over the validation set */
            const flow_ref *r = &J->val.sample[(int64_t)(i + j) * J->val.n / J->n_val];
            if (!flow_set_sample(ctx, &J->val, r, J->synthesis, vox->data + nv * j, intent->data + SF_FLOW_ATTRIBUTES * j,
                                 target->data + (size_t)C * nv * j, J->scratch)) return ctx->result;
        }
        if (sf_flownet_forward(t, &J->model.net, vox, intent, 0, &out) != SF_OK) return ctx->result;
        if (!J->synthesis && J->model.flow_unit != 1.0f) {
            size_t q;
            for (q = 0; q < out.out->size; q++) out.out->data[q] *= J->model.flow_unit;   /* back to cube units */
        }
        if (J->synthesis) {
            if (!(loss = sf_flownet_loss(t, &J->model.net, &out, target))) return ctx->result;
            sum += loss->data[0] * nb;
            count += nb;
        } else {
            for (j = 0; j < nb; j++) {
                const flow_ref *r = &J->val.sample[(int64_t)(i + j) * J->val.n / J->n_val];
                double e = flow_point_error(ctx, &J->val.shards[r->shard], r->index, &J->field, out.out->data + 3 * nv * j, J->moved);
                if (e >= 0) { sum += e; count++; }
            }
        }
    }
    *val_loss = count ? sum / count : 0;
    sf_train_metric(m, J->synthesis ? "val_bce" : "val_error", *val_loss);
    return SF_OK;
}

static int train_progress(void *user, const sf_train_progress *p)
{
    train_job *J = (train_job *)user;
    char note[160];
    if (p->event == SF_TRAIN_EVENT_VALIDATION) {
        J->last_val = p->val_loss;
        fprintf(stderr, "%sstep %lld: validation %s %.4f%s (best %.4f)\n", J->bar.tty ? "\r\033[K" : "", (long long)p->step,
                J->synthesis ? "bce" : "error", p->val_loss, p->improved ? " *" : "", p->best_val_loss);
    }
    J->last_step = p->step;
    snprintf(note, sizeof note, "loss %.5f%s%.3f, %.1f samples/s", p->loss, J->last_val >= 0 ? ", val " : "",
             J->last_val >= 0 ? J->last_val : 0.0, p->samples_per_s);
    if (J->last_val < 0) snprintf(note, sizeof note, "loss %.5f, %.1f samples/s", p->loss, p->samples_per_s);
    if (p->total_steps > 0) J->bar.total = (double)p->total_steps;
    cli_progress_update(&J->bar, (double)p->step, note);
    return 0;
}

static int parse_lr(const char *s, float *out)
{
    char *end;
    double v = strtod(s, &end);
    if (*end || !(v > 0 && v < 1)) return 0;
    *out = (float)v;
    return 1;
}

int flow_parse_types(const char *s, int *mask)
{
    *mask = 0;
    while (*s) {
        int t, len = 0, hit = -1;
        while (s[len] && s[len] != ',') len++;
        for (t = 0; t < SF_FLOW_DATA_TYPE_COUNT; t++)
            if ((int)strlen(sf_flow_data_type_name(t)) == len && strncmp(s, sf_flow_data_type_name(t), (size_t)len) == 0) hit = t;
        if (hit < 0) return 0;
        *mask |= 1 << hit;
        s += len;
        if (*s == ',') s++;
    }
    return *mask != 0;
}

/* MODEL.safetensors -> MODEL (the base the side files are named after) */
static void model_base(const char *out, char *base, size_t cap)
{
    size_t n = strlen(out);
    snprintf(base, cap, "%s", out);
    if (n > 12 && strcmp(out + n - 12, ".safetensors") == 0 && n - 12 < cap) base[n - 12] = 0;
}

int cmd_flow_train(int argc, char **argv)
{
    sf_context ctx = {SF_OK, {0}, NULL, NULL, NULL, 0, NULL, NULL, 0, 0};
    const char *arch_s = NULL, *data = NULL, *cat_s = NULL, *out = NULL, *finetune = NULL;
    int types = 0, epochs = 0, batch = 8, threads = 1, resume = 0, he = 0, i, arch = -1, category, rc = EXIT_FAILED;
    int val_every = 250, val_samples = 240, ckpt_every = 100, lr_set = 0, zero_out = 0, warmup = 0, cosine = 0, point_loss = 0;
    long long max_steps = 0;
    double minutes = 0, clip = 0;
    float lr = 2e-4f, beta1 = 0.5f, bn_momentum = 0;
    uint64_t seed = 1;
    char base[1024], last_path[1100], best_path[1100], log_path[1100], manifest[1024], dataset_path[1100];
    sf_thread_pool *pool = NULL;
    static train_job J;
    sf_trainer tr;
    sf_trainer_options o;
    sf_flownet_options no;
    int sv[5], si[2], trainer_ok = 0;
    size_t nv;
    double t_start = now_seconds();
    memset(&J, 0, sizeof J);
    for (i = 2; i < argc; i++) {
        const char *a = argv[i];
        int more = i + 1 < argc;
        if (is_help(a)) { fputs(flow_train_help, stdout); return EXIT_OK; }
        else if (strcmp(a, "--arch") == 0 && more) arch_s = argv[++i];
        else if (strcmp(a, "--data") == 0 && more) data = argv[++i];
        else if (strcmp(a, "--category") == 0 && more) cat_s = argv[++i];
        else if (strcmp(a, "--types") == 0 && more) { if (!flow_parse_types(argv[++i], &types)) return usage_error("flow train: --types '%s' (mesh, points, scan, comma-separated)", argv[i]); }
        else if (strcmp(a, "--epochs") == 0 && more) { if ((epochs = parse_count(argv[++i])) < 0) return usage_error("flow train: bad --epochs '%s'", argv[i]); }
        else if (strcmp(a, "--steps") == 0 && more) { int s = parse_count(argv[++i]); if (s < 0) return usage_error("flow train: bad --steps '%s'", argv[i]); max_steps = s; }
        else if (strcmp(a, "--minutes") == 0 && more) { char *e; minutes = strtod(argv[++i], &e); if (*e || !(minutes > 0 && minutes < 1e6)) return usage_error("flow train: bad --minutes '%s'", argv[i]); }
        else if (strcmp(a, "--batch") == 0 && more) { if ((batch = parse_count(argv[++i])) < 0 || batch > 256) return usage_error("flow train: bad --batch '%s'", argv[i]); }
        else if (strcmp(a, "--lr") == 0 && more) { if (!parse_lr(argv[++i], &lr)) return usage_error("flow train: bad --lr '%s' (0 < lr < 1)", argv[i]); lr_set = 1; }
        else if (strcmp(a, "--seed") == 0 && more) { char *e; seed = strtoull(argv[++i], &e, 10); if (*e) return usage_error("flow train: bad --seed '%s'", argv[i]); }
        else if (strcmp(a, "--threads") == 0 && more) { if ((threads = parse_count(argv[++i])) < 0 || threads > 256) return usage_error("flow train: bad --threads '%s'", argv[i]); }
        else if (strcmp(a, "--val-every") == 0 && more) { if ((val_every = parse_count(argv[++i])) < 0) return usage_error("flow train: bad --val-every '%s'", argv[i]); }
        else if (strcmp(a, "--val-samples") == 0 && more) { if ((val_samples = parse_count(argv[++i])) < 0) return usage_error("flow train: bad --val-samples '%s'", argv[i]); }
        else if (strcmp(a, "--checkpoint-every") == 0 && more) { if ((ckpt_every = parse_count(argv[++i])) < 0) return usage_error("flow train: bad --checkpoint-every '%s'", argv[i]); }
        else if (strcmp(a, "--finetune-from") == 0 && more) finetune = argv[++i];
        else if (strcmp(a, "--he-init") == 0) he = 1;
        else if (strcmp(a, "--zero-output") == 0) zero_out = 1;
        else if (strcmp(a, "--cosine") == 0) cosine = 1;
        else if (strcmp(a, "--point-loss") == 0) point_loss = 1;
        else if (strcmp(a, "--bn-momentum") == 0 && more) { char *e; double v = strtod(argv[++i], &e); if (*e || !(v > 0 && v <= 1)) return usage_error("flow train: --bn-momentum '%s' (0 to 1)", argv[i]); bn_momentum = (float)v; }
        else if (strcmp(a, "--beta1") == 0 && more) { char *e; double v = strtod(argv[++i], &e); if (*e || !(v >= 0 && v < 1)) return usage_error("flow train: --beta1 '%s' (0 to 1)", argv[i]); beta1 = (float)v; }
        else if (strcmp(a, "--warmup") == 0 && more) { if ((warmup = parse_count(argv[++i])) < 0) return usage_error("flow train: bad --warmup '%s'", argv[i]); }
        else if (strcmp(a, "--clip-norm") == 0 && more) { char *e; clip = strtod(argv[++i], &e); if (*e || !(clip >= 0 && clip < 1e6)) return usage_error("flow train: bad --clip-norm '%s'", argv[i]); }
        else if (strcmp(a, "--resume") == 0) resume = 1;
        else if (strcmp(a, "-o") == 0 && more) out = argv[++i];
        else return usage_error("flow train: unknown option '%s'", a);
    }
    if (!data || !cat_s || !out || (!arch_s && !finetune)) { fputs(flow_train_help, stderr); return EXIT_USAGE; }
    if (arch_s && (arch = sf_flow_arch_from_name(arch_s)) < 0) return usage_error("flow train: unknown --arch '%s' (F1-16, F2-16, F1-32, F2-32, S1-32, S2-32)", arch_s);
    if ((category = sf_shape_category_from_name(cat_s)) < 0) return usage_error("flow train: unknown --category '%s' (car, shoe, chair, airplane)", cat_s);
    if (!epochs && !max_steps && !(minutes > 0)) epochs = 1;
    model_base(out, base, sizeof base);
    snprintf(last_path, sizeof last_path, "%s.last.ckpt", base);
    snprintf(best_path, sizeof best_path, "%s.best.ckpt", base);
    snprintf(log_path, sizeof log_path, "%s.log.jsonl", base);
    snprintf(dataset_path, sizeof dataset_path, "%s/dataset.json", data);
    if (!read_text_file(dataset_path, manifest, sizeof manifest)) { fprintf(stderr, "shapeflow: flow train: %s is missing: not a flow dataset (shapeflow flow data makes one)\n", dataset_path); return EXIT_FAILED; }
    if (threads > 1) { pool = sf_thread_pool_create(threads); sf_context_set_thread_pool(&ctx, pool); }
    flow_mpi_attach(&ctx);
    if (batch % ctx.n_replicas) { fprintf(stderr, "shapeflow: flow train: --batch %d does not split over %d ranks\n", batch, ctx.n_replicas); goto done; }
    J.ctx = &ctx;
    J.batch = batch;
    J.micro = batch / ctx.n_replicas;
    J.seed = seed;
    J.perm_epoch = -1;
    J.last_val = -1;
    /* the model: fresh, or the one to fine-tune */
    if (finetune) {
        if (sf_flow_model_load(&ctx, finetune, 1, &J.model) != SF_OK) { rc = fail_ctx(&ctx); goto done; }
        if (arch >= 0 && arch != (int)J.model.net.arch) { fprintf(stderr, "shapeflow: flow train: %s is %s, not %s\n", finetune, sf_flow_arch_name(J.model.net.arch), arch_s); goto done; }
        if (J.model.category != category) { fprintf(stderr, "shapeflow: flow train: %s is a %s model, not %s\n", finetune, sf_shape_category_name(J.model.category), cat_s); goto done; }
        arch = (int)J.model.net.arch;
        if (!lr_set) lr = 1e-6f;
    }
    J.synthesis = arch == SF_FLOW_S1_32 || arch == SF_FLOW_S2_32;
    if (!types) types = (1 << SF_FLOW_DATA_TYPE_COUNT) - 1;
    if (!flow_set_load(&ctx, &J.train, data, cat_s, "train", types, 0, J.synthesis)) goto done;
    {
        char probe[1200];
        snprintf(probe, sizeof probe, "%s/%s/val-0000.safetensors", data, cat_s);
        if (!file_exists(probe)) { if (ctx.replica == 0) fprintf(stderr, "shapeflow: flow train: warning: %s/%s has no validation shards (too few shapes): no validation, the last weights are the model\n", data, cat_s); }
        else if (!flow_set_load(&ctx, &J.val, data, cat_s, "val", types, 1, J.synthesis)) goto done;
    }
    if (!finetune) {
        memset(&no, 0, sizeof no);
        no.he_init = he;
        no.zero_output = zero_out;
        no.seed = seed;
        if (sf_flow_model_init(&ctx, &J.model, (sf_flow_arch)arch, category, J.train.basis, &no) != SF_OK) { rc = fail_ctx(&ctx); goto done; }
    } else if (J.model.basis != J.train.basis) {
        fprintf(stderr, "shapeflow: flow train: %s uses the %s basis, the data %s\n", finetune, sf_ffd_basis_name(J.model.basis), sf_ffd_basis_name(J.train.basis));
        goto done;
    }
    if (J.model.net.res != J.train.res) {
        fprintf(stderr, "shapeflow: flow train: %s works at %d^3 but %s/%s has %d^3 shards (make them with flow data --res %d)\n",
                sf_flow_arch_name(J.model.net.arch), J.model.net.res, data, cat_s, J.train.res, J.model.net.res);
        goto done;
    }
    if (bn_momentum > 0) J.model.net.bn_momentum = bn_momentum;
    J.model.types = J.train.types_seen;
    snprintf(J.model.dataset, sizeof J.model.dataset, "%s", manifest);
    J.n_val = val_samples < J.val.n ? val_samples : J.val.n;
    nv = (size_t)J.train.res * J.train.res * J.train.res;
    sv[0] = J.micro; sv[1] = 1; sv[2] = sv[3] = sv[4] = J.train.res;
    si[0] = J.micro; si[1] = SF_FLOW_ATTRIBUTES;
    J.vox = sf_tensor_create(&ctx, 5, sv, 0);
    J.intent = sf_tensor_create(&ctx, 2, si, 0);
    sv[1] = J.synthesis ? 1 : 3;
    J.target = sf_tensor_create(&ctx, 5, sv, 0);
    J.perm = (int32_t *)malloc(sizeof(int32_t) * (size_t)J.train.n);
    J.scratch = (float *)malloc(sizeof(float) * nv);
    J.moved = (float *)malloc(sizeof(float) * 3 * 65536);
    if (!J.vox || !J.intent || !J.target || !J.perm || !J.scratch || !J.moved ||
        sf_flow_field_alloc(&ctx, &J.field, J.train.res, &J.train.cube, J.train.basis) != SF_OK) { fprintf(stderr, "shapeflow: out of memory\n"); goto done; }
    if (point_loss && !J.synthesis) {
        int sh, q;
        J.point_loss = 1;
        J.max_points = 0;
        for (sh = 0; sh < J.train.n_shards; sh++)
            for (q = 0; q < J.train.shards[sh].n; q++) {
                int64_t np = J.train.shards[sh].eval_offset[q + 1] - J.train.shards[sh].eval_offset[q];
                if (np > J.max_points) J.max_points = (int)(np < 65536 ? np : 65536);
            }
        J.pt_offset = (int32_t *)calloc((size_t)J.micro + 1, sizeof(int32_t));
        J.pt_idx = (int32_t *)malloc(sizeof(int32_t) * 64 * (size_t)J.micro * (size_t)(J.max_points + 1));
        J.pt_w = (float *)malloc(sizeof(float) * 64 * (size_t)J.micro * (size_t)(J.max_points + 1));
        J.pt_target = (float *)malloc(sizeof(float) * 3 * (size_t)J.micro * (size_t)(J.max_points + 1));
        if (!J.pt_offset || !J.pt_idx || !J.pt_w || !J.pt_target) { fprintf(stderr, "shapeflow: out of memory\n"); goto done; }
        if (J.max_points == 0) { fprintf(stderr, "shapeflow: flow train: --point-loss: the training samples have no evaluation points\n"); goto done; }
    }
    if (J.train.n < batch) { fprintf(stderr, "shapeflow: flow train: %d training samples, fewer than a batch of %d\n", J.train.n, batch); goto done; }
    memset(&o, 0, sizeof o);
    o.params = &J.model.net.params;
    o.buffers = &J.model.net.buffers;
    o.batch = train_batch;
    o.loss = train_loss;
    o.validate = J.n_val > 0 ? train_validate : NULL;
    o.progress = train_progress;
    o.user = &J;
    o.steps_per_epoch = J.train.n / batch;
    o.batch_size = J.micro;
    o.max_epochs = epochs;
    o.max_steps = max_steps;
    o.max_minutes = minutes;
    o.adam.lr = lr;
    o.adam.beta1 = beta1;
    o.adam.beta2 = 0.999f;
    o.clip_norm = (float)clip;
    o.warmup_steps = warmup;
    o.cosine_decay = cosine;
    o.val_every = val_every;
    o.checkpoint_path = last_path;
    o.best_path = best_path;
    o.checkpoint_every = ckpt_every;
    o.resume = resume;
    o.stop = cli_catch_stop();
    o.seed = seed;
    if (!resume && file_exists(last_path)) {
        fprintf(stderr, "shapeflow: flow train: %s exists: pass --resume to continue that run, or remove it\n", last_path);
        goto done;
    }
    if (ctx.replica == 0) {
        J.log = fopen(log_path, resume ? "a" : "w");
        if (!J.log) { fprintf(stderr, "shapeflow: flow train: cannot write %s: %s\n", log_path, strerror(errno)); goto done; }
        o.log = cli_log_write;
        o.log_user = J.log;
    }
    if (sf_trainer_init(&ctx, &tr, &o) != SF_OK) { rc = fail_ctx(&ctx); goto done; }
    trainer_ok = 1;
    if (ctx.replica == 0) {
        double id_err = 0;
        int n_id = 0;
        char types_s[64], id_s[64], ranks_s[48];
        for (i = 0; i < J.n_val && !J.synthesis; i++) {   /* the identity's error on the same samples, for scale */
            const flow_ref *r = &J.val.sample[(int64_t)i * J.val.n / J.n_val];
            double e = flow_point_error(&ctx, &J.val.shards[r->shard], r->index, &J.field, NULL, J.moved);
            if (e >= 0) { id_err += e; n_id++; }
        }
        types_s[0] = 0;
        for (i = 0; i < SF_FLOW_DATA_TYPE_COUNT; i++)
            if (J.train.types_seen & (1 << i)) { strcat(types_s, types_s[0] ? "," : ""); strcat(types_s, sf_flow_data_type_name(i)); }
        if (n_id) snprintf(id_s, sizeof id_s, " (identity error %.3f)", id_err / n_id);
        else id_s[0] = 0;
        if (ctx.n_replicas > 1) snprintf(ranks_s, sizeof ranks_s, " over %d MPI ranks", ctx.n_replicas);
        else ranks_s[0] = 0;
        fprintf(stderr, "flow train: %s%s on %s of %s: %d training samples (%s), %d validation%s, batch %d%s, lr %g, %d steps an epoch%s\n",
                sf_flow_arch_name(J.model.net.arch), finetune ? " (fine-tuning)" : "", cat_s, data, J.train.n, types_s, J.n_val,
                id_s, batch, ranks_s, (double)lr, o.steps_per_epoch, tr.resumed ? " (resumed)" : "");
        cli_progress_start(&J.bar, "flow train", max_steps > 0 ? (double)max_steps : epochs > 0 ? (double)epochs * o.steps_per_epoch : 0, "steps");
    } else J.bar.quiet_seconds = 1e30;
    if (sf_trainer_run(&tr) != SF_OK) {
        if (ctx.replica == 0) cli_progress_end(&J.bar, (double)tr.step, "failed");
        rc = fail_ctx(&ctx);
        goto done;
    }
    if (ctx.replica == 0) {
        char best_step[32], val[64], lr_s[32], beta1_s[32], batch_s[16], secs[32], seed_s[32], clip_s[32], warm_s[16];
        const char *extra[32];
        int ne = 0;
        sf_params view;
        cli_progress_end(&J.bar, (double)tr.step, sf_train_stop_name(tr.stop_reason));
        /* the best validation's weights are what the model file holds */
        if (file_exists(best_path)) {
            if (sf_flownet_state(&ctx, &J.model.net, &view) != SF_OK || sf_checkpoint_load(&ctx, best_path, &view, NULL) != SF_OK) {
                rc = fail_ctx(&ctx); goto done;
            }
            sf_flownet_state_release(&view);
        }
        J.model.steps = tr.step;
        snprintf(best_step, sizeof best_step, "%lld", (long long)tr.best_step);
        snprintf(val, sizeof val, "%.6g", tr.best_val);
        snprintf(lr_s, sizeof lr_s, "%g", (double)lr);
        snprintf(batch_s, sizeof batch_s, "%d", batch);
        snprintf(secs, sizeof secs, "%.1f", tr.elapsed);
        snprintf(seed_s, sizeof seed_s, "%llu", (unsigned long long)seed);
        extra[ne++] = "best_step"; extra[ne++] = best_step;
        extra[ne++] = J.synthesis ? "val_bce" : "val_error"; extra[ne++] = val;
        extra[ne++] = "lr"; extra[ne++] = lr_s;
        snprintf(beta1_s, sizeof beta1_s, "%g", (double)beta1);
        extra[ne++] = "beta1"; extra[ne++] = beta1_s;
        extra[ne++] = "batch"; extra[ne++] = batch_s;
        snprintf(clip_s, sizeof clip_s, "%g", clip);
        extra[ne++] = "clip_norm"; extra[ne++] = clip_s;
        snprintf(warm_s, sizeof warm_s, "%d", warmup);
        extra[ne++] = "warmup"; extra[ne++] = warm_s;
        extra[ne++] = "lr_decay"; extra[ne++] = cosine ? "cosine" : "none";
        extra[ne++] = "loss"; extra[ne++] = J.synthesis ? "bce" : point_loss ? "points" : "dense";
        extra[ne++] = "train_seconds"; extra[ne++] = secs;
        extra[ne++] = "seed"; extra[ne++] = seed_s;
        extra[ne++] = "init"; extra[ne++] = finetune ? "finetuned" : he ? (zero_out ? "he,zero-output" : "he") : (zero_out ? "normal(0,0.015),zero-output" : "normal(0,0.015)");
        if (finetune) { extra[ne++] = "finetuned_from"; extra[ne++] = finetune; }
        if (sf_flow_model_save(&ctx, out, &J.model, extra, ne / 2) != SF_OK) { rc = fail_ctx(&ctx); goto done; }
        if (tr.stop_reason != SF_TRAIN_STOP_REQUESTED) remove(best_path);
        if (tr.best_step >= 0) snprintf(val, sizeof val, "best validation %s %.4f at step %lld", J.synthesis ? "bce" : "error", tr.best_val, (long long)tr.best_step);
        else snprintf(val, sizeof val, "no validation: the last weights");
        fprintf(stderr, "flow train: %s: %lld steps (%s), %s, %.1f s training, %.1f s in all\n", out,
                (long long)tr.step, sf_train_stop_name(tr.stop_reason), val, tr.elapsed, now_seconds() - t_start);
        if (tr.stop_reason == SF_TRAIN_STOP_REQUESTED) fprintf(stderr, "flow train: stopped; --resume continues from %s\n", last_path);
    }
    /* interrupted: the work is saved, but the run did not finish (exit 1, as every long command) */
    rc = tr.stop_reason == SF_TRAIN_STOP_REQUESTED ? EXIT_FAILED : EXIT_OK;
done:
    if (trainer_ok) sf_trainer_release(&tr);
    if (J.log) fclose(J.log);
    sf_tensor_destroy(J.vox); sf_tensor_destroy(J.intent); sf_tensor_destroy(J.target);
    free(J.perm); free(J.scratch); free(J.moved);
    sf_flow_field_free(&J.field);
    free(J.pt_offset); free(J.pt_idx); free(J.pt_w); free(J.pt_target);
    sf_flow_model_free(&J.model);
    flow_set_free(&J.train); flow_set_free(&J.val);
    flow_mpi_detach(&ctx);
    sf_context_release(&ctx);
    if (pool) sf_thread_pool_destroy(pool);
    return rc;
}

int cmd_flow_info(int argc, char **argv)
{
    sf_context ctx = {SF_OK, {0}, NULL, NULL, NULL, 0, NULL, NULL, 0, 0};
    const char *path = NULL;
    int json = 0, i, k, shown = 0;
    sf_safetensors st;
    unsigned char *bytes;
    size_t size;
    sf_flow_model m;
    static const char *keys[] = {"arch", "res", "category", "attributes", "basis", "lo", "hi", "convention", "types", "steps",
                                 "best_step", "val_error", "val_bce", "lr", "beta1", "batch", "clip_norm", "warmup", "lr_decay", "loss", "flow_unit", "init", "seed", "train_seconds",
                                 "finetuned_from", "dataset"};
    for (i = 2; i < argc; i++) {
        if (is_help(argv[i])) { fputs(flow_info_help, stdout); return EXIT_OK; }
        else if (strcmp(argv[i], "--json") == 0) json = 1;
        else if (argv[i][0] == '-') return usage_error("flow info: unknown option '%s'", argv[i]);
        else if (!path) path = argv[i];
        else return usage_error("flow info: one MODEL only ('%s')", argv[i]);
    }
    if (!path) { fputs(flow_info_help, stderr); return EXIT_USAGE; }
    /* everything checked as a use would check it, then the metadata shown */
    if (sf_flow_model_load(&ctx, path, 0, &m) != SF_OK) return fail_ctx(&ctx);
    if (sf_read_file(&ctx, path, &bytes, &size) != SF_OK || sf_safetensors_parse(&ctx, bytes, size, &st) != SF_OK) return fail_ctx(&ctx);
    if (json) printf("{");
    for (k = 0; k < (int)(sizeof keys / sizeof keys[0]); k++) {
        const char *v = sf_flow_model_meta(&st, keys[k]);
        if (!v) continue;
        if (json) {
            printf("%s\"%s\":", shown++ ? "," : "", keys[k]);
            if (strcmp(keys[k], "dataset") == 0 && v[0] == '{') fputs(v, stdout);
            else json_string(stdout, v);
        } else printf("%-15s %s\n", keys[k], v);
    }
    if (json) printf(",\"parameters\":%lu}\n", (unsigned long)sf_flownet_num_params(&m.net));
    else printf("%-15s %lu\n", "parameters", (unsigned long)sf_flownet_num_params(&m.net));
    sf_safetensors_free(&st);
    free(bytes);
    sf_flow_model_free(&m);
    sf_context_release(&ctx);
    return EXIT_OK;
}
