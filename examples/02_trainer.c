/* 02_trainer: the training loop (sf_trainer) as a long run needs it: mini-batches drawn through a
   seeded permutation, a warm-up and a cosine decay of the rate, validation with the best weights
   kept, checkpoints, and a run stopped half-way (as by Ctrl-C or a crash) that resumes to the bit.
   The model is a small MLP that learns the occupancy of a torus (inside: 1, outside: 0) from
   random points, by binary cross-entropy. The same run is made twice: straight through, and
   stopped at step 150 then resumed from its checkpoint by a fresh trainer; both must end with the
   same bits in every weight. Fails unless they do and the held-out accuracy is above 97%.
   Writes build/02_trainer.last.ckpt and build/02_trainer.best.ckpt (safetensors).
       cc -std=c99 -O2 examples/02_trainer.c -lm -o trainer && ./trainer                       */
#define _POSIX_C_SOURCE 200809L    /* clock_gettime under -std=c99: the trainer's times */
#define SHAPEFLOW_IMPLEMENTATION
#include "../shapeflow.h"
#include <stdlib.h>
#include <math.h>
#include <stdio.h>
#include <string.h>

#define N_TRAIN 4096
#define N_VAL 1024
#define BATCH 128
#define HIDDEN 48
#define STEPS 600
#define STOP_AT 150
#define MIN_ACCURACY 0.97

typedef struct problem {
    sf_params ps;
    float train_x[N_TRAIN * 3], train_y[N_TRAIN];
    float val_x[N_VAL * 3], val_y[N_VAL];
    float bx[BATCH * 3], by[BATCH];   /* the current mini-batch */
    int32_t perm[N_TRAIN];
    int perm_epoch;                   /* the epoch perm was drawn for (-1: none) */
    int stop_at;                      /* the progress callback stops the run here (0: never) */
} problem;

/* a torus about +y: major radius 0.5, minor radius 0.2, in the cube [-1, 1]^3 */
static float inside_torus(const float *p)
{
    float ring = sqrtf(p[0] * p[0] + p[2] * p[2]) - 0.5f;
    return ring * ring + p[1] * p[1] < 0.2f * 0.2f ? 1.0f : 0.0f;
}

static void make_points(sf_rng *rng, int n, float *x, float *y)
{
    int i, k;
    for (i = 0; i < n; i++) {
        for (k = 0; k < 3; k++) x[3 * i + k] = 2 * sf_rng_uniform(rng) - 1;
        x[3 * i + 1] *= 0.4f;             /* half the points near the torus's plane: fewer trivial outsides */
        y[i] = inside_torus(x + 3 * i);
    }
}

/* (N, 3) -> (N, HIDDEN) -> (N, HIDDEN) -> (N, 1) logits */
static sf_tensor *occupancy_forward(sf_tape *t, sf_params *ps, sf_tensor *x)
{
    sf_tensor *h = sf_relu(t, sf_linear(t, x, sf_params_find(ps, "l1.weight"), sf_params_find(ps, "l1.bias")));
    h = sf_relu(t, sf_linear(t, h, sf_params_find(ps, "l2.weight"), sf_params_find(ps, "l2.bias")));
    return sf_linear(t, h, sf_params_find(ps, "l3.weight"), sf_params_find(ps, "l3.bias"));
}

/* The batch source: the step's place in its epoch's permutation decides the samples, so any
   step can be replayed, which is what makes a resumed run equal to an unbroken one. */
static sf_result next_batch(void *user, sf_context *ctx, const sf_train_batch *b)
{
    problem *pb = (problem *)user;
    int i;
    (void)ctx;
    if (pb->perm_epoch != b->epoch) {
        sf_train_permutation(7, b->epoch, N_TRAIN, pb->perm);
        pb->perm_epoch = b->epoch;
    }
    for (i = 0; i < BATCH; i++) {
        int s = pb->perm[b->index * BATCH + i];
        memcpy(pb->bx + 3 * i, pb->train_x + 3 * s, 3 * sizeof(float));
        pb->by[i] = pb->train_y[s];
    }
    return SF_OK;
}

static sf_tensor *bce_loss(void *user, sf_tape *t, const sf_train_batch *b, sf_train_metrics *m)
{
    problem *pb = (problem *)user;
    int s_x[2] = {BATCH, 3}, s_y[2] = {BATCH, 1};
    (void)b; (void)m;
    return sf_bce_with_logits(t, occupancy_forward(t, &pb->ps, sf_tape_from(t, 2, s_x, pb->bx)), sf_tape_from(t, 2, s_y, pb->by));
}

/* accuracy on the held-out points (the tape records nothing here) */
static double accuracy(problem *pb, sf_tape *t)
{
    int s_x[2] = {N_VAL, 3}, i, right = 0;
    sf_tensor *logit = occupancy_forward(t, &pb->ps, sf_tape_from(t, 2, s_x, pb->val_x));
    if (!logit) return -1;
    for (i = 0; i < N_VAL; i++) right += (logit->data[i] > 0) == (pb->val_y[i] > 0.5f);
    return (double)right / N_VAL;
}

/* validation: lower is better, so the error rate */
static sf_result validate(void *user, sf_tape *t, const sf_train_batch *b, double *val_loss, sf_train_metrics *m)
{
    double acc = accuracy((problem *)user, t);
    (void)b;
    if (acc < 0) return SF_ERR_INVALID;
    *val_loss = 1.0 - acc;
    sf_train_metric(m, "accuracy", acc);
    return SF_OK;
}

static int show_progress(void *user, const sf_train_progress *p)
{
    problem *pb = (problem *)user;
    if (p->event == SF_TRAIN_EVENT_VALIDATION)
        printf("  step %3lld  lr %.5f  loss %.4f  held-out accuracy %.1f%%%s\n", (long long)p->step, p->lr, p->loss,
               100.0 * (1.0 - p->val_loss), p->improved ? "  (best: kept)" : "");
    return pb->stop_at > 0 && p->event == SF_TRAIN_EVENT_STEP && p->step == pb->stop_at;   /* non-zero: stop here */
}

static void init_weights(sf_context *ctx, problem *pb)
{
    int s_w1[2] = {HIDDEN, 3}, s_b[1] = {HIDDEN}, s_w2[2] = {HIDDEN, HIDDEN}, s_w3[2] = {1, HIDDEN}, s_b3[1] = {1};
    sf_rng rng;
    sf_rng_seed(&rng, 11, 0);   /* the same start for both runs */
    sf_params_free(&pb->ps);
    memset(&pb->ps, 0, sizeof pb->ps);
    sf_init_he_uniform(sf_params_add(ctx, &pb->ps, "l1.weight", 2, s_w1), &rng);
    sf_params_add(ctx, &pb->ps, "l1.bias", 1, s_b);
    sf_init_he_uniform(sf_params_add(ctx, &pb->ps, "l2.weight", 2, s_w2), &rng);
    sf_params_add(ctx, &pb->ps, "l2.bias", 1, s_b);
    sf_init_he_uniform(sf_params_add(ctx, &pb->ps, "l3.weight", 2, s_w3), &rng);
    sf_params_add(ctx, &pb->ps, "l3.bias", 1, s_b3);
    pb->perm_epoch = -1;
}

/* One trainer: a fresh run, or (resume) one that continues from the checkpoint. */
static int run(sf_context *ctx, problem *pb, int resume, int stop_at, sf_trainer *tr)
{
    sf_trainer_options to;
    memset(&to, 0, sizeof to);      /* zeroed options are the defaults */
    to.params = &pb->ps;
    to.batch = next_batch;
    to.loss = bce_loss;
    to.validate = validate;
    to.progress = show_progress;
    to.user = pb;
    to.steps_per_epoch = N_TRAIN / BATCH;
    to.batch_size = BATCH;
    to.max_steps = STEPS;
    to.adam.lr = 1e-2f;
    to.warmup_steps = 30;           /* the rate rises over the first 30 steps ... */
    to.cosine_decay = 1;            /* ... and falls to 0 at step STEPS */
    to.val_every = 100;
    to.checkpoint_path = "build/02_trainer.last.ckpt";   /* the last state, for resuming */
    to.best_path = "build/02_trainer.best.ckpt";         /* the best validation's state */
    to.checkpoint_every = 50;
    to.resume = resume;
    to.seed = 3;
    pb->stop_at = stop_at;
    if (sf_trainer_init(ctx, tr, &to) != SF_OK || sf_trainer_run(tr) != SF_OK) {
        fprintf(stderr, "02_trainer: %s\n", ctx->message);
        return 0;
    }
    return 1;
}

int main(void)
{
    sf_context ctx = {SF_OK, {0}, NULL, NULL, NULL, 0, NULL, NULL, 0, 0};
    static problem pb;
    static float straight[HIDDEN * HIDDEN + 8 * HIDDEN + 8];
    sf_trainer tr;
    sf_tape tape;
    sf_rng rng;
    int i, n = 0, same = 1;
    double acc;

    sf_rng_seed(&rng, 2025, 0);
    make_points(&rng, N_TRAIN, pb.train_x, pb.train_y);
    make_points(&rng, N_VAL, pb.val_x, pb.val_y);
    printf("02_trainer: an MLP 3-%d-%d-1 learns a torus's occupancy from %d points (batch %d, %d steps, Adam 1e-2,\n"
           "            30 warm-up steps, cosine decay)\n", HIDDEN, HIDDEN, N_TRAIN, BATCH, STEPS);

    printf("run 1, straight through:\n");
    remove("build/02_trainer.last.ckpt");
    init_weights(&ctx, &pb);
    if (!run(&ctx, &pb, 0, 0, &tr)) return 1;
    sf_trainer_release(&tr);
    for (i = 0; i < pb.ps.count; i++) {   /* keep its final weights */
        memcpy(straight + n, pb.ps.tensors[i]->data, sizeof(float) * pb.ps.tensors[i]->size);
        n += (int)pb.ps.tensors[i]->size;
    }

    printf("run 2, stopped at step %d (a checkpoint is saved there) ...\n", STOP_AT);
    remove("build/02_trainer.last.ckpt");
    init_weights(&ctx, &pb);
    if (!run(&ctx, &pb, 0, STOP_AT, &tr)) return 1;
    printf("  stopped: %s after %lld steps\n", sf_train_stop_name(tr.stop_reason), (long long)tr.step);
    sf_trainer_release(&tr);
    printf("... and resumed by a new trainer from build/02_trainer.last.ckpt:\n");
    init_weights(&ctx, &pb);   /* whatever is in memory: the checkpoint decides */
    if (!run(&ctx, &pb, 1, 0, &tr)) return 1;
    printf("  resumed at step %d, ended at step %lld; best validation at step %lld\n", STOP_AT, (long long)tr.step, (long long)tr.best_step);
    sf_trainer_release(&tr);

    n = 0;
    for (i = 0; i < pb.ps.count; i++) {
        if (memcmp(straight + n, pb.ps.tensors[i]->data, sizeof(float) * pb.ps.tensors[i]->size) != 0) same = 0;
        n += (int)pb.ps.tensors[i]->size;
    }
    sf_tape_init(&tape, &ctx);
    tape.no_grad = 1;
    acc = accuracy(&pb, &tape);
    sf_tape_release(&tape);
    printf("the resumed run's weights %s the straight run's (%d floats); held-out accuracy %.1f%%\n",
           same ? "equal, bit for bit," : "DIFFER from", n, 100.0 * acc);
    sf_params_free(&pb.ps);
    sf_context_release(&ctx);
    if (!same) { fprintf(stderr, "02_trainer: a resumed run must give the bits of an unbroken one\n"); return 1; }
    if (acc < MIN_ACCURACY) { fprintf(stderr, "02_trainer: accuracy %.3f is below %.2f: it did not learn\n", acc, MIN_ACCURACY); return 1; }
    return 0;
}
