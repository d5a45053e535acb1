#define _POSIX_C_SOURCE 200809L
/* The training loop: learning, exact resume, replicas against micro-batches (in-process replicas
   on threads, the same arithmetic the MPI adapter does), NaN handling, budgets, early stopping,
   the best checkpoint, the JSON-lines log, and bad input. */
#define SHAPEFLOW_IMPLEMENTATION
#include "../shapeflow.h"
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include "sf_test.h"
#include <pthread.h>
#include <unistd.h>

/* A small regression problem: y = sin(3 x0) + x1 x2 over 256 samples, batches of 16 (per shard). */
#define N_SAMPLES 256
#define DIM 3
#define HID 24
typedef struct model {
    sf_context *ctx;
    sf_params ps;
    float xs[N_SAMPLES * DIM], ys[N_SAMPLES];
    float bx[64 * DIM], by[64];
    int batch;                /* samples per shard */
    int32_t perm[N_SAMPLES];
    int perm_epoch;
    uint64_t seed;
    int nan_at_step;          /* 1-based step whose loss is NaN; 0: none */
    int nan_grad_at_step;     /* 1-based step with a finite loss and a NaN gradient */
    int stop_at_step;         /* progress asks to stop after this step; 0: never */
    int raise_signal;         /* at stop_at_step, raise SIGINT (its handler sets the flag) */
    int constant_val;         /* validation returns 1.0 always (for early stopping) */
    int progress_calls, val_calls;
    float lr_at[64];          /* the rate of each step (1-based), as progress reports it */
} model;

static void model_init(sf_context *ctx, model *md, uint64_t seed)
{
    int s1[2] = {HID, DIM}, s2[2] = {1, HID}, b1[1] = {HID}, b2[1] = {1}, i;
    sf_rng rng;
    memset(md, 0, sizeof *md);
    md->ctx = ctx;
    md->batch = 16;
    md->perm_epoch = -1;
    md->seed = seed;
    sf_rng_seed(&rng, 7, 0);
    for (i = 0; i < N_SAMPLES; i++) {
        float *x = md->xs + DIM * i;
        x[0] = 2 * sf_rng_uniform(&rng) - 1; x[1] = 2 * sf_rng_uniform(&rng) - 1; x[2] = 2 * sf_rng_uniform(&rng) - 1;
        md->ys[i] = sinf(3 * x[0]) + x[1] * x[2];
    }
    sf_rng_seed(&rng, seed, 1);
    sf_init_xavier_uniform(sf_params_add(ctx, &md->ps, "l1.weight", 2, s1), &rng);
    sf_params_add(ctx, &md->ps, "l1.bias", 1, b1);
    sf_init_xavier_uniform(sf_params_add(ctx, &md->ps, "l2.weight", 2, s2), &rng);
    sf_params_add(ctx, &md->ps, "l2.bias", 1, b2);
}

static sf_result src_batch(void *user, sf_context *ctx, const sf_train_batch *b)
{
    model *md = (model *)user;
    int j, global = md->batch * b->n_shards;
    (void)ctx;
    if (md->perm_epoch != b->epoch) { sf_train_permutation(md->seed, b->epoch, N_SAMPLES, md->perm); md->perm_epoch = b->epoch; }
    for (j = 0; j < md->batch; j++) {
        int k = md->perm[((size_t)b->index * global + (size_t)b->shard * md->batch + j) % N_SAMPLES];
        memcpy(md->bx + DIM * j, md->xs + DIM * k, DIM * sizeof(float));
        md->by[j] = md->ys[k];
    }
    return SF_OK;
}

static sf_tensor *forward(model *md, sf_tape *t, const float *x, int n)
{
    int sx[2] = {n, DIM};
    sf_tensor *h = sf_tanh(t, sf_linear(t, sf_tape_from(t, 2, sx, x), sf_params_find(&md->ps, "l1.weight"),
                                        sf_params_find(&md->ps, "l1.bias")));
    return sf_linear(t, h, sf_params_find(&md->ps, "l2.weight"), sf_params_find(&md->ps, "l2.bias"));
}

static sf_tensor *src_loss(void *user, sf_tape *t, const sf_train_batch *b, sf_train_metrics *m)
{
    model *md = (model *)user;
    int sy[2] = {md->batch, 1};
    sf_tensor *loss = sf_mse(t, forward(md, t, md->bx, md->batch), sf_tape_from(t, 2, sy, md->by));
    if (loss && md->nan_at_step && b->step + 1 == md->nan_at_step) loss->data[0] = NAN;  /* a poisoned step */
    if (loss && md->nan_grad_at_step && b->step + 1 == md->nan_grad_at_step) {
        /* 0 x sqrt(w - w): the value is 0, the gradient 0 x inf = NaN */
        sf_tensor *w = sf_params_find(&md->ps, "l1.weight");
        loss = sf_add(t, loss, sf_scale(t, sf_mean(t, sf_sqrt(t, sf_sub(t, w, w))), 0.0f));
    }
    if (loss) sf_train_metric(m, "rmse", sqrt(loss->data[0]));
    return loss;
}

/* validation: the first 64 samples (a fixed set; replicas take halves) */
static sf_result src_validate(void *user, sf_tape *t, const sf_train_batch *b, double *val, sf_train_metrics *m)
{
    model *md = (model *)user;
    int n = 64 / b->n_shards, sy[2] = {n, 1};
    sf_tensor *loss = sf_mse(t, forward(md, t, md->xs + (size_t)DIM * n * b->shard, n), sf_tape_from(t, 2, sy, md->ys + n * b->shard));
    md->val_calls++;
    if (!loss) return t->error;
    *val = md->constant_val ? 1.0 : loss->data[0];
    sf_train_metric(m, "val_rmse", sqrt(loss->data[0]));
    return SF_OK;
}

static int src_progress(void *user, const sf_train_progress *p)
{
    model *md = (model *)user;
    md->progress_calls++;
    if (p->event == SF_TRAIN_EVENT_STEP && p->step >= 1 && p->step < 64) md->lr_at[p->step] = p->lr;
    if (p->event == SF_TRAIN_EVENT_STEP && md->stop_at_step && p->step == md->stop_at_step) {
        if (md->raise_signal) { raise(SIGINT); return 0; }
        return 1;
    }
    return 0;
}

static void base_options(model *md, sf_trainer_options *o)
{
    memset(o, 0, sizeof *o);
    o->params = &md->ps;
    o->batch = src_batch;
    o->loss = src_loss;
    o->validate = src_validate;
    o->progress = src_progress;
    o->user = md;
    o->steps_per_epoch = N_SAMPLES / 16;
    o->batch_size = 16;
    o->adam.lr = 3e-2f;
    o->clip_norm = 5.0f;
    o->val_every = 8;
    o->seed = md->seed;
    sf_lr_schedule_add(NULL, &o->schedule, 0, 3e-2f);
    sf_lr_schedule_add(NULL, &o->schedule, 3, 1e-2f);
}

static int same_bits(const sf_params *a, const sf_params *b)
{
    int i;
    if (a->count != b->count) return 0;
    for (i = 0; i < a->count; i++)
        if (a->tensors[i]->size != b->tensors[i]->size ||
            memcmp(a->tensors[i]->data, b->tensors[i]->data, a->tensors[i]->size * sizeof(float)) != 0) return 0;
    return 1;
}

static volatile sig_atomic_t sigint_flag;
static void on_sigint(int sig) { (void)sig; sigint_flag = 1; }

static char dir[256];
static void path_of(char *out, size_t cap, const char *name) { snprintf(out, cap, "%s/%s", dir, name); }

static int file_write(void *user, const void *data, size_t size) { return fwrite(data, 1, size, (FILE *)user) != size; }
static int failing_log(void *user, const void *data, size_t size) { (void)user; (void)data; (void)size; return 1; }

static int read_all(const char *path, unsigned char **buf, size_t *n)
{
    sf_context c = {SF_OK, {0}, NULL, NULL, NULL, 0, NULL, NULL, 0, 0};
    return sf_read_file(&c, path, buf, n) == SF_OK;
}

/* ------------------------------------------------------------------ it learns */
static void test_trainer_learns_and_logs(void)
{
    sf_context ctx = {SF_OK, {0}, NULL, NULL, NULL, 0, NULL, NULL, 0, 0};
    model md;
    sf_trainer tr;
    sf_trainer_options o;
    char logp[300], line[2048];
    FILE *lf;
    int n_step = 0, n_val = 0;
    double first = -1, last = -1;
    path_of(logp, sizeof logp, "learn.jsonl");
    model_init(&ctx, &md, 11);
    base_options(&md, &o);
    o.max_epochs = 40;
    lf = fopen(logp, "w");
    o.log = file_write;
    o.log_user = lf;
    o.log_every = 4;
    CHECK(sf_trainer_init(&ctx, &tr, &o) == SF_OK);
    CHECK(sf_trainer_run(&tr) == SF_OK);
    fclose(lf);
    CHECK(tr.stop_reason == SF_TRAIN_STOP_EPOCHS);
    CHECK(tr.step == 40 * 16);
    /* the log: one line every 4 steps and one per validation (every 8 steps), valid fields */
    lf = fopen(logp, "r");
    while (lf && fgets(line, sizeof line, lf)) {
        const char *p;
        if (strstr(line, "\"event\":\"step\"")) {
            n_step++;
            CHECK(strstr(line, "\"loss\":") && strstr(line, "\"rmse\":") && strstr(line, "\"lr\":") && strstr(line, "\"time\":"));
            p = strstr(line, "\"loss\":");
            if (p) { if (first < 0) first = atof(p + 7); last = atof(p + 7); }
        } else if (strstr(line, "\"event\":\"validation\"")) {
            n_val++;
            CHECK(strstr(line, "\"val_loss\":") && strstr(line, "\"val_val_rmse\":") && strstr(line, "\"improved\":"));
        } else CHECK(0);
    }
    if (lf) fclose(lf);
    CHECK(n_step == 640 / 4);
    CHECK(n_val == 640 / 8);
    CHECK(md.val_calls == 80);
    CHECK(md.progress_calls == 640 + 80);
    /* the target has variance ~0.55; a trained net explains 98% of it (measured: last
       logged 0.0125, best validation 0.011; the bounds leave a factor 1.6) */
    printf("  loss: first logged %.4f, last %.5f; best validation %.5f at step %lld\n", first, last, tr.best_val, (long long)tr.best_step);
    CHECK(first > 0.1 && last < 0.02 && tr.best_val < 0.02);
    sf_trainer_release(&tr);
    sf_params_free(&md.ps);
    sf_context_release(&ctx);
}

/* ------------------------------------------------------------------ exact resume */
/* An uninterrupted run of 100 steps (epoch boundaries, a schedule change at epoch 3, clipping,
   validations, the best checkpoint) against the same run stopped at step `stop` and resumed. */
static void resume_case(int stop, int use_flag)
{
    sf_context ctx = {SF_OK, {0}, NULL, NULL, NULL, 0, NULL, NULL, 0, 0};
    model a, b;
    sf_trainer ta, tb;
    sf_trainer_options o;
    char ck[300], best[300];
    void (*old_handler)(int) = signal(SIGINT, on_sigint);
    path_of(ck, sizeof ck, "resume_last.safetensors");
    path_of(best, sizeof best, "resume_best.safetensors");
    remove(ck); remove(best);
    model_init(&ctx, &a, 5);
    base_options(&a, &o);
    o.max_steps = 100;
    CHECK(sf_trainer_init(&ctx, &ta, &o) == SF_OK && sf_trainer_run(&ta) == SF_OK);

    model_init(&ctx, &b, 5);
    b.stop_at_step = stop;
    b.raise_signal = use_flag;
    sigint_flag = 0;
    base_options(&b, &o);
    o.max_steps = 100;
    o.checkpoint_path = ck;
    o.best_path = best;
    o.stop = &sigint_flag;
    CHECK(sf_trainer_init(&ctx, &tb, &o) == SF_OK && sf_trainer_run(&tb) == SF_OK);
    signal(SIGINT, old_handler);
    CHECK(tb.stop_reason == SF_TRAIN_STOP_REQUESTED);
    CHECK(tb.step == stop);     /* the flag is seen at the next boundary: nothing is lost */
    sf_trainer_release(&tb);
    sf_params_free(&b.ps);
    /* a new process: new model, fresh parameters, resumed from the file */
    sigint_flag = 0;
    model_init(&ctx, &b, 5);
    base_options(&b, &o);
    o.max_steps = 100;
    o.checkpoint_path = ck;
    o.best_path = best;
    o.resume = 1;
    CHECK(sf_trainer_init(&ctx, &tb, &o) == SF_OK);
    CHECK(tb.resumed && tb.step == stop);
    CHECK(sf_trainer_run(&tb) == SF_OK);
    CHECK(tb.step == 100 && tb.stop_reason == SF_TRAIN_STOP_STEPS);
    CHECK(same_bits(&a.ps, &b.ps));                 /* parameters, to the bit */
    CHECK(same_bits(&ta.opt.state, &tb.opt.state)); /* Adam's moments too */
    CHECK(ta.best_val == tb.best_val && ta.best_step == tb.best_step && ta.bad_evals == tb.bad_evals);
    CHECK(ta.last_loss == tb.last_loss);
    /* the best checkpoint holds the state of the best validation */
    {
        sf_safetensors st;
        CHECK(sf_safetensors_load_file(&ctx, best, &st) == SF_OK);
        CHECK(sf_safetensors_meta(&st, "trainer.step") && atoll(sf_safetensors_meta(&st, "trainer.step")) == ta.best_step);
        sf_safetensors_free(&st);
    }
    sf_trainer_release(&ta); sf_trainer_release(&tb);
    sf_params_free(&a.ps); sf_params_free(&b.ps);
    sf_context_release(&ctx);
}
static void test_trainer_resume_bit_identical(void)
{
    resume_case(37, 0);   /* mid-epoch, stopped by the progress callback */
    resume_case(48, 1);   /* at a validation and an epoch boundary, stopped by a real SIGINT */
}

/* ------------------------------------------------------------------ replicas */
/* In-process replicas: threads that meet at a barrier and add in rank order, as the MPI adapter. */
#define N_REPL 2
typedef struct hub {
    pthread_mutex_t mu;
    pthread_cond_t cv;
    int arrived, generation;
    float *slots[N_REPL];
    size_t n;
} hub;
typedef struct replica_arg { hub *h; int rank; } replica_arg;
static void hub_wait(hub *h)
{
    int gen;
    pthread_mutex_lock(&h->mu);
    gen = h->generation;
    if (++h->arrived == N_REPL) { h->arrived = 0; h->generation++; pthread_cond_broadcast(&h->cv); }
    else while (gen == h->generation) pthread_cond_wait(&h->cv, &h->mu);
    pthread_mutex_unlock(&h->mu);
}
static int hub_allreduce(void *user, float *data, size_t n)
{
    replica_arg *a = (replica_arg *)user;
    hub *h = a->h;
    float *sum;
    size_t j;
    int r;
    h->slots[a->rank] = data;
    h->n = n;
    hub_wait(h);                         /* every replica's data is in place */
    sum = (float *)malloc(n * sizeof(float));
    for (j = 0; j < n; j++) {
        float s = h->slots[0][j];
        for (r = 1; r < N_REPL; r++) s += h->slots[r][j];
        sum[j] = s;
    }
    hub_wait(h);                         /* every replica has read every slot */
    memcpy(data, sum, n * sizeof(float));
    free(sum);
    return 0;
}
typedef struct replica_job { replica_arg arg; model md; sf_trainer tr; sf_context ctx; sf_result r; int stop_at; } replica_job;
static void *replica_main(void *p)
{
    replica_job *J = (replica_job *)p;
    sf_trainer_options o;
    memset(&J->ctx, 0, sizeof J->ctx);
    J->ctx.allreduce = hub_allreduce;
    J->ctx.allreduce_user = &J->arg;
    J->ctx.replica = J->arg.rank;
    J->ctx.n_replicas = N_REPL;
    model_init(&J->ctx, &J->md, 5 + (uint64_t)J->arg.rank * 0);   /* the same data seed everywhere */
    if (J->arg.rank == 1) {              /* replica 1 starts from other weights: init aligns them */
        size_t q;
        for (q = 0; q < J->md.ps.tensors[0]->size; q++) J->md.ps.tensors[0]->data[q] += 1.0f;
    }
    base_options(&J->md, &o);
    o.max_steps = 60;
    J->md.stop_at_step = J->stop_at;     /* only replica 0 runs the progress callback */
    J->r = sf_trainer_init(&J->ctx, &J->tr, &o);
    if (J->r == SF_OK) J->r = sf_trainer_run(&J->tr);
    return NULL;
}
static void test_trainer_replicas_equal_microbatches(void)
{
    sf_context ctx = {SF_OK, {0}, NULL, NULL, NULL, 0, NULL, NULL, 0, 0};
    static replica_job jobs[N_REPL];
    pthread_t th[N_REPL];
    hub h;
    model one;
    sf_trainer t1;
    sf_trainer_options o;
    int r;
    memset(&h, 0, sizeof h);
    pthread_mutex_init(&h.mu, NULL);
    pthread_cond_init(&h.cv, NULL);
    for (r = 0; r < N_REPL; r++) { memset(&jobs[r], 0, sizeof jobs[r]); jobs[r].arg.h = &h; jobs[r].arg.rank = r; }
    for (r = 0; r < N_REPL; r++) pthread_create(&th[r], NULL, replica_main, &jobs[r]);
    for (r = 0; r < N_REPL; r++) pthread_join(th[r], NULL);
    /* one process, two micro-batches a step: the same global batch of 32 */
    model_init(&ctx, &one, 5);
    base_options(&one, &o);
    o.max_steps = 60;
    o.accumulate = N_REPL;
    CHECK(sf_trainer_init(&ctx, &t1, &o) == SF_OK && sf_trainer_run(&t1) == SF_OK);
    for (r = 0; r < N_REPL; r++) {
        CHECK(jobs[r].r == SF_OK);
        CHECK(jobs[r].tr.step == 60);
        CHECK(same_bits(&one.ps, &jobs[r].md.ps));            /* every replica has the single run's bits */
        CHECK(same_bits(&t1.opt.state, &jobs[r].tr.opt.state));
        /* validation: the mean of two halves' means against one mean of 64 squares, in float: a
           few ulps apart (relative 1e-6 is ~8 ulps) */
        CHECK_NEAR(jobs[r].tr.best_val, t1.best_val, 1e-6 * t1.best_val);
    }
    /* and that is not trivially so: batch 16 without accumulation ends elsewhere */
    {
        model m16;
        sf_trainer t16;
        model_init(&ctx, &m16, 5);
        base_options(&m16, &o);
        o.max_steps = 60;
        CHECK(sf_trainer_init(&ctx, &t16, &o) == SF_OK && sf_trainer_run(&t16) == SF_OK);
        CHECK(!same_bits(&one.ps, &m16.ps));
        sf_trainer_release(&t16);
        sf_params_free(&m16.ps);
    }
    for (r = 0; r < N_REPL; r++) { sf_trainer_release(&jobs[r].tr); sf_params_free(&jobs[r].md.ps); sf_context_release(&jobs[r].ctx); }
    /* replica 0's progress callback asks to stop after step 10: its vote goes out with step 11's
       reduction and every replica stops there, none waits for the others (a hang would end the
       test by timeout) */
    for (r = 0; r < N_REPL; r++) { memset(&jobs[r], 0, sizeof jobs[r]); jobs[r].arg.h = &h; jobs[r].arg.rank = r; jobs[r].stop_at = 10; }
    for (r = 0; r < N_REPL; r++) pthread_create(&th[r], NULL, replica_main, &jobs[r]);
    for (r = 0; r < N_REPL; r++) pthread_join(th[r], NULL);
    for (r = 0; r < N_REPL; r++) {
        CHECK(jobs[r].r == SF_OK && jobs[r].tr.stop_reason == SF_TRAIN_STOP_REQUESTED);
        CHECK(jobs[r].tr.step == 11);
        CHECK(same_bits(&jobs[0].md.ps, &jobs[r].md.ps));
    }
    for (r = 0; r < N_REPL; r++) { sf_trainer_release(&jobs[r].tr); sf_params_free(&jobs[r].md.ps); sf_context_release(&jobs[r].ctx); }
    sf_trainer_release(&t1);
    sf_params_free(&one.ps);
    sf_context_release(&ctx);
}

/* ------------------------------------------------------------------ NaN */
static void test_trainer_nan_keeps_checkpoint(void)
{
    sf_context ctx = {SF_OK, {0}, NULL, NULL, NULL, 0, NULL, NULL, 0, 0};
    model md;
    sf_trainer tr;
    sf_trainer_options o;
    char ck[300];
    unsigned char *before = NULL, *after = NULL;
    size_t nb = 0, na = 0;
    path_of(ck, sizeof ck, "nan_last.safetensors");
    remove(ck);
    model_init(&ctx, &md, 3);
    md.nan_at_step = 23;
    base_options(&md, &o);
    o.max_steps = 100;
    o.checkpoint_path = ck;
    o.checkpoint_every = 10;
    CHECK(sf_trainer_init(&ctx, &tr, &o) == SF_OK);
    CHECK(sf_trainer_run(&tr) == SF_ERR_RANGE);
    printf("  %s\n", ctx.message);
    CHECK(strstr(ctx.message, "step 23") && strstr(ctx.message, "NaN"));
    CHECK(tr.step == 22);
    CHECK(read_all(ck, &before, &nb));
    /* the file is the one of step 20 (a validation at 16, checkpoints every 10): untouched */
    {
        sf_safetensors st;
        CHECK(sf_safetensors_parse(&ctx, before, nb, &st) == SF_OK);
        CHECK(sf_safetensors_meta(&st, "trainer.step") && strcmp(sf_safetensors_meta(&st, "trainer.step"), "20") == 0);
        sf_safetensors_free(&st);
    }
    /* running again ends at the same step, still without saving */
    CHECK(sf_trainer_run(&tr) == SF_ERR_RANGE && tr.step == 22);
    CHECK(read_all(ck, &after, &na) && na == nb && memcmp(before, after, nb) == 0);
    free(before); free(after);
    sf_trainer_release(&tr);
    /* a finite loss with a NaN gradient: with clipping it is seen before the update (the
       parameters stay as they were), without it just after; both name the step */
    {
        int clip;
        for (clip = 0; clip < 2; clip++) {
            float w0[HID * DIM];
            sf_params_free(&md.ps);
            model_init(&ctx, &md, 3);       /* fresh weights: the clip-less run poisoned them */
            md.nan_grad_at_step = 9;
            base_options(&md, &o);
            o.max_steps = 100;
            o.clip_norm = clip ? 5.0f : 0.0f;
            CHECK(sf_trainer_init(&ctx, &tr, &o) == SF_OK);
            CHECK(sf_trainer_run(&tr) == SF_ERR_RANGE);
            printf("  %s\n", ctx.message);
            CHECK(strstr(ctx.message, "step 9") && strstr(ctx.message, "gradient is NaN"));
            memcpy(w0, sf_params_find(&md.ps, "l1.weight")->data, sizeof w0);
            CHECK(tr.step == 8);
            if (clip) { size_t q; for (q = 0; q < HID * DIM; q++) CHECK(isfinite(w0[q])); }
            sf_trainer_release(&tr);
        }
    }
    sf_params_free(&md.ps);
    sf_context_release(&ctx);
}

/* ------------------------------------------------------------------ budgets, early stop */
static double fake_clock_value;
static double fake_clock(void *user) { (void)user; fake_clock_value += 1.0; return fake_clock_value; }

static void test_trainer_budgets_and_early_stop(void)
{
    sf_context ctx = {SF_OK, {0}, NULL, NULL, NULL, 0, NULL, NULL, 0, 0};
    model md;
    sf_trainer tr;
    sf_trainer_options o;
    /* steps vs epochs: whichever first */
    model_init(&ctx, &md, 1);
    base_options(&md, &o);
    o.max_steps = 50; o.max_epochs = 2;     /* 32 steps */
    CHECK(sf_trainer_init(&ctx, &tr, &o) == SF_OK && sf_trainer_run(&tr) == SF_OK);
    CHECK(tr.step == 32 && tr.stop_reason == SF_TRAIN_STOP_EPOCHS);
    sf_trainer_release(&tr);
    /* time: a clock that advances one second a reading; 0.5 minutes end the run long before 10^6 steps */
    base_options(&md, &o);
    o.max_steps = 1000000; o.max_minutes = 0.5; o.clock = fake_clock;
    fake_clock_value = 0;
    CHECK(sf_trainer_init(&ctx, &tr, &o) == SF_OK && sf_trainer_run(&tr) == SF_OK);
    CHECK(tr.stop_reason == SF_TRAIN_STOP_TIME && tr.step > 0 && tr.step < 40 && tr.elapsed >= 30.0);
    sf_trainer_release(&tr);
    /* early stopping: a validation that never improves after the first */
    md.constant_val = 1;
    base_options(&md, &o);
    o.max_steps = 1000; o.patience = 3; o.val_every = 5;
    CHECK(sf_trainer_init(&ctx, &tr, &o) == SF_OK && sf_trainer_run(&tr) == SF_OK);
    CHECK(tr.stop_reason == SF_TRAIN_STOP_EARLY && tr.step == 20 && tr.best_step == 5 && tr.bad_evals == 3);
    sf_trainer_release(&tr);
    sf_params_free(&md.ps);
    sf_context_release(&ctx);
}

/* The cosine decay: step s (from 0) of a 40-step run at lr (1 + cos(pi s / 40)) / 2 times the
   base rate, after the warm-up's ramp, down to 0 at the end; over a time budget, by the time spent
   (a clock of one second a reading); refused over a time budget with replicas. */
static void test_trainer_cosine_decay(void)
{
    sf_context ctx = {SF_OK, {0}, NULL, NULL, NULL, 0, NULL, NULL, 0, 0};
    model md;
    sf_trainer tr;
    sf_trainer_options o;
    int s, ok = 1;
    model_init(&ctx, &md, 1);
    base_options(&md, &o);
    o.schedule.n = 0;                  /* the optimizer's rate throughout */
    o.adam.lr = 1e-2f;
    o.max_steps = 40; o.warmup_steps = 4; o.cosine_decay = 1;
    CHECK(sf_trainer_init(&ctx, &tr, &o) == SF_OK && sf_trainer_run(&tr) == SF_OK);
    for (s = 0; s < 40; s++) {
        double want = 1e-2 * 0.5 * (1.0 + cos(3.14159265358979 * s / 40.0)) * (s < 4 ? (s + 1) / 4.0 : 1.0);
        if (fabs(md.lr_at[s + 1] - want) > 1e-7 + 1e-5 * want) ok = 0;   /* a float rate */
    }
    CHECK(ok);
    CHECK(md.lr_at[40] < 2e-3f * 1e-2f);   /* the last step runs at 0.15% of the base rate */
    sf_trainer_release(&tr);
    /* time: 20 readings a step-ish; the rate only falls, and ends below a tenth of the base */
    base_options(&md, &o);
    o.schedule.n = 0; o.adam.lr = 1e-2f; o.cosine_decay = 1;
    o.max_steps = 1000000; o.max_minutes = 0.5; o.clock = fake_clock;
    fake_clock_value = 0;
    memset(md.lr_at, 0, sizeof md.lr_at);
    CHECK(sf_trainer_init(&ctx, &tr, &o) == SF_OK && sf_trainer_run(&tr) == SF_OK);
    CHECK(tr.stop_reason == SF_TRAIN_STOP_TIME && tr.step > 2 && tr.step < 60);
    for (s = 2; s <= tr.step && s < 64; s++) if (md.lr_at[s] > md.lr_at[s - 1]) ok = 0;
    CHECK(ok && md.lr_at[1] > 0.9e-2f && md.lr_at[tr.step < 64 ? tr.step : 63] < 1e-3f);
    sf_trainer_release(&tr);
    sf_params_free(&md.ps);
    sf_context_release(&ctx);
}

/* A checkpoint of this model's layout with l2.weight named `l2_name`, and with one extra
   tensor when `extra`: another model's file for the resume checks. */
static int save_variant(sf_context *ctx, model *md, const char *path, const char *l2_name, int extra)
{
    sf_params ps;
    sf_trainer t;
    sf_trainer_options o;
    int s1[2] = {HID, DIM}, b1[1] = {HID}, s2[2] = {1, HID}, b2[1] = {1}, s3[1] = {3}, ok;
    memset(&ps, 0, sizeof ps);
    sf_params_add(ctx, &ps, "l1.weight", 2, s1);
    sf_params_add(ctx, &ps, "l1.bias", 1, b1);
    sf_params_add(ctx, &ps, l2_name, 2, s2);
    sf_params_add(ctx, &ps, "l2.bias", 1, b2);
    if (extra) sf_params_add(ctx, &ps, "extra", 1, s3);
    base_options(md, &o);
    o.params = &ps;
    o.max_steps = 1;
    ok = sf_trainer_init(ctx, &t, &o) == SF_OK && sf_trainer_save(&t, path) == SF_OK;
    sf_trainer_release(&t);
    sf_params_free(&ps);
    return ok;
}

/* ------------------------------------------------------------------ bad input */
static void test_trainer_bad_input(void)
{
    sf_context ctx = {SF_OK, {0}, NULL, NULL, NULL, 0, NULL, NULL, 0, 0};
    model md, other;
    sf_trainer tr;
    sf_trainer_options o;
    char ck[300], trunc[300];
    unsigned char *before = NULL, *after = NULL;
    size_t nb = 0, na = 0;
    int s_other[2] = {HID + 1, DIM};
    model_init(&ctx, &md, 2);
    base_options(&md, &o); o.max_steps = 5; o.batch = NULL;
    CHECK(sf_trainer_init(&ctx, &tr, &o) == SF_ERR_INVALID && strstr(ctx.message, "batch source"));
    base_options(&md, &o); o.max_steps = 5; o.loss = NULL;
    CHECK(sf_trainer_init(&ctx, &tr, &o) == SF_ERR_INVALID && strstr(ctx.message, "no loss"));
    base_options(&md, &o);
    CHECK(sf_trainer_init(&ctx, &tr, &o) == SF_ERR_INVALID && strstr(ctx.message, "no budget"));
    base_options(&md, &o); o.max_steps = 5; o.steps_per_epoch = 0;
    CHECK(sf_trainer_init(&ctx, &tr, &o) == SF_ERR_INVALID);
    CHECK(sf_trainer_init(&ctx, &tr, NULL) == SF_ERR_INVALID);
    /* a checkpoint of another model (a shape differs) is refused and left alone */
    path_of(ck, sizeof ck, "other.safetensors");
    remove(ck);
    memset(&other, 0, sizeof other);
    model_init(&ctx, &other, 2);
    sf_params_free(&other.ps);
    memset(&other.ps, 0, sizeof other.ps);
    sf_params_add(&ctx, &other.ps, "l1.weight", 2, s_other);
    sf_params_add(&ctx, &other.ps, "l1.bias", 1, s_other);
    sf_params_add(&ctx, &other.ps, "l2.weight", 2, s_other);
    sf_params_add(&ctx, &other.ps, "l2.bias", 1, s_other);
    base_options(&other, &o); o.max_steps = 2; o.checkpoint_path = ck;
    o.loss = src_loss;
    {
        sf_trainer t2;
        /* written directly (the other model cannot run this data) */
        CHECK(sf_trainer_init(&ctx, &t2, &o) == SF_OK && sf_trainer_save(&t2, ck) == SF_OK);
        sf_trainer_release(&t2);
    }
    CHECK(read_all(ck, &before, &nb));
    base_options(&md, &o); o.max_steps = 5; o.checkpoint_path = ck; o.resume = 1;
    CHECK(sf_trainer_init(&ctx, &tr, &o) == SF_ERR_SHAPE);
    printf("  %s\n", ctx.message);
    CHECK(strstr(ctx.message, "other.safetensors") && strstr(ctx.message, "l1.weight"));
    CHECK(read_all(ck, &after, &na) && na == nb && memcmp(before, after, nb) == 0);
    free(after); after = NULL;
    /* names that differ: a model with one more tensor, and one with a renamed tensor */
    {
        char ck2[300];
        path_of(ck2, sizeof ck2, "bigger.safetensors");
        CHECK(save_variant(&ctx, &md, ck2, "l2.weight", 1));
        base_options(&md, &o); o.max_steps = 5; o.checkpoint_path = ck2; o.resume = 1;
        CHECK(sf_trainer_init(&ctx, &tr, &o) == SF_ERR_SHAPE && strstr(ctx.message, "another model"));
        CHECK(save_variant(&ctx, &md, ck2, "l2.w", 0));
        base_options(&md, &o); o.max_steps = 5; o.checkpoint_path = ck2; o.resume = 1;
        CHECK(sf_trainer_init(&ctx, &tr, &o) == SF_ERR_FORMAT && strstr(ctx.message, "'l2.weight' is missing"));
    }
    /* a log that cannot be written ends the run with an error */
    {
        base_options(&md, &o); o.max_steps = 5; o.log = failing_log;
        CHECK(sf_trainer_init(&ctx, &tr, &o) == SF_OK);
        CHECK(sf_trainer_run(&tr) == SF_ERR_IO && strstr(ctx.message, "log"));
        sf_trainer_release(&tr);
    }
    /* another seed is refused too */
    {
        sf_trainer t3;
        base_options(&md, &o); o.max_steps = 3; o.checkpoint_path = ck;
        CHECK(sf_trainer_init(&ctx, &t3, &o) == SF_OK && sf_trainer_run(&t3) == SF_OK);
        sf_trainer_release(&t3);
        base_options(&md, &o); o.max_steps = 5; o.checkpoint_path = ck; o.resume = 1; o.seed = 99;
        CHECK(sf_trainer_init(&ctx, &tr, &o) == SF_ERR_INVALID && strstr(ctx.message, "seed"));
        free(before);
        CHECK(read_all(ck, &before, &nb));
    }
    /* a truncated checkpoint on resume: a one-line error naming the file, nothing written */
    path_of(trunc, sizeof trunc, "trunc.safetensors");
    {
        FILE *f = fopen(trunc, "wb");
        size_t k;
        if (f) { fwrite(before, 1, nb / 2, f); fclose(f); }
        base_options(&md, &o); o.max_steps = 5; o.checkpoint_path = trunc; o.resume = 1;
        CHECK(sf_trainer_init(&ctx, &tr, &o) == SF_ERR_FORMAT);
        printf("  %s\n", ctx.message);
        CHECK(strstr(ctx.message, "trunc.safetensors") != NULL && strchr(ctx.message, '\n') == NULL);
        CHECK(read_all(trunc, &after, &na) && na == nb / 2 && memcmp(before, after, na) == 0);
        /* every truncation fails cleanly */
        for (k = 0; k < nb; k += 97) {
            sf_trainer t4;
            base_options(&md, &o); o.max_steps = 5;
            CHECK(sf_trainer_init(&ctx, &t4, &o) == SF_OK);
            CHECK(sf_trainer_load_memory(&t4, before, k, "cut") != SF_OK);
            sf_trainer_release(&t4);
        }
    }
    free(before); free(after);
    sf_params_free(&md.ps);
    sf_params_free(&other.ps);
    sf_context_release(&ctx);
}

/* ------------------------------------------------------------------ permutation */
static void test_train_permutation(void)
{
    int32_t p[100], q[100], seen[100];
    int i;
    sf_train_permutation(1, 0, 100, p);
    sf_train_permutation(1, 1, 100, q);
    memset(seen, 0, sizeof seen);
    for (i = 0; i < 100; i++) { CHECK(p[i] >= 0 && p[i] < 100); if (p[i] >= 0 && p[i] < 100) seen[p[i]]++; }
    for (i = 0; i < 100; i++) CHECK(seen[i] == 1);
    CHECK(memcmp(p, q, sizeof p) != 0);        /* epochs differ */
    sf_train_permutation(1, 0, 100, q);
    CHECK(memcmp(p, q, sizeof p) == 0);        /* and replay */
}

int main(void)
{
    snprintf(dir, sizeof dir, "/tmp/sf_test_train_%d", (int)getpid());
    {
        char cmd[300];
        snprintf(cmd, sizeof cmd, "mkdir -p %s", dir);
        if (system(cmd) != 0) { printf("FAIL cannot make %s\n", dir); return 1; }
    }
    RUN(test_train_permutation);
    RUN(test_trainer_learns_and_logs);
    RUN(test_trainer_resume_bit_identical);
    RUN(test_trainer_replicas_equal_microbatches);
    RUN(test_trainer_nan_keeps_checkpoint);
    RUN(test_trainer_budgets_and_early_stop);
    RUN(test_trainer_cosine_decay);
    RUN(test_trainer_bad_input);
    {
        char cmd[300];
        snprintf(cmd, sizeof cmd, "rm -rf %s", dir);
        if (system(cmd) != 0) printf("  could not remove %s\n", dir);
    }
    TEST_MAIN_END();
}
