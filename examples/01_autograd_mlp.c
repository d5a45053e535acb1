/* 01_autograd_mlp: a small MLP learns f(x, y) = sin(pi x) cos(pi y) on [-1, 1]^2 with Adam,
   through the training loop (sf_trainer: the caller gives a batch source and a loss).
   It prints the loss curve, writes the training log (build/01_autograd_mlp.jsonl) and the learned
   function next to the target as a PNG picture (build/01_autograd_mlp.png), and fails unless
   the held-out error is small.
       cc -std=c99 -O2 examples/01_autograd_mlp.c -lm -o mlp && ./mlp                          */
#define _POSIX_C_SOURCE 200809L    /* clock_gettime under -std=c99: the log's times and rates */
#define SHAPEFLOW_IMPLEMENTATION
#include "../shapeflow.h"
#include <math.h>
#include <stdlib.h>
#include <string.h>
#include <stdio.h>

#define N_TRAIN 512
#define HIDDEN 64
#define STEPS 2000
#define GRID 64
/* The target has variance 0.25; an MSE below 0.004 means the net explains over 98% of it. */
#define MAX_TEST_MSE 0.004f

static float target(float x, float y) { return sinf(3.14159265f * x) * cosf(3.14159265f * y); }

/* (N, 2) -> (N, HIDDEN) -> (N, HIDDEN) -> (N, 1) */
static sf_tensor *mlp_forward(sf_tape *t, sf_params *ps, sf_tensor *x)
{
    sf_tensor *h = sf_tanh(t, sf_linear(t, x, sf_params_find(ps, "l1.weight"), sf_params_find(ps, "l1.bias")));
    h = sf_tanh(t, sf_linear(t, h, sf_params_find(ps, "l2.weight"), sf_params_find(ps, "l2.bias")));
    return sf_linear(t, h, sf_params_find(ps, "l3.weight"), sf_params_find(ps, "l3.bias"));
}

typedef struct problem {
    sf_params ps;
    float xs[N_TRAIN * 2], ys[N_TRAIN];
} problem;

/* The trainer's callbacks: the whole training set is one batch, so the source has nothing to do. */
static sf_result full_batch(void *user, sf_context *ctx, const sf_train_batch *b)
{
    (void)user; (void)ctx; (void)b;
    return SF_OK;
}

static sf_tensor *mse_loss(void *user, sf_tape *t, const sf_train_batch *b, sf_train_metrics *m)
{
    problem *pb = (problem *)user;
    int s_x[2] = {N_TRAIN, 2}, s_y[2] = {N_TRAIN, 1};
    (void)b; (void)m;
    return sf_mse(t, mlp_forward(t, &pb->ps, sf_tape_from(t, 2, s_x, pb->xs)), sf_tape_from(t, 2, s_y, pb->ys));
}

static int write_log(void *user, const void *data, size_t size) { return fwrite(data, 1, size, (FILE *)user) != size; }

static int show_progress(void *user, const sf_train_progress *p)
{
    (void)user;
    if (p->step == 1 || p->step % 200 == 0) {
        int bar = (int)(60 * p->loss / 0.3);
        printf("  step %4lld  train loss %.5f  %.*s\n", (long long)p->step, p->loss, bar > 60 ? 60 : bar < 0 ? 0 : bar,
               "############################################################");
    }
    return 0;   /* non-zero would stop the run */
}

int main(void)
{
    sf_context ctx = {SF_OK, {0}, NULL, NULL, NULL, 0, NULL, NULL, 0, 0};
    static problem pb;
    sf_params *ps = &pb.ps;
    sf_trainer tr;
    sf_trainer_options to;
    sf_tape tape;
    sf_rng rng;
    static float grid_x[GRID * GRID * 2], grid_y[GRID * GRID];
    int s_w1[2] = {HIDDEN, 2}, s_b1[1] = {HIDDEN}, s_w2[2] = {HIDDEN, HIDDEN}, s_w3[2] = {1, HIDDEN}, s_b3[1] = {1};
    int s_gx[2] = {GRID * GRID, 2}, s_gy[2] = {GRID * GRID, 1};
    int i, px, py;
    float test_mse = 1e9f;

    sf_rng_seed(&rng, 2024, 0);
    for (i = 0; i < N_TRAIN; i++) {
        pb.xs[2 * i] = 2 * sf_rng_uniform(&rng) - 1;
        pb.xs[2 * i + 1] = 2 * sf_rng_uniform(&rng) - 1;
        pb.ys[i] = target(pb.xs[2 * i], pb.xs[2 * i + 1]);
    }
    for (py = 0; py < GRID; py++)       /* held-out test points: a regular grid */
        for (px = 0; px < GRID; px++) {
            i = py * GRID + px;
            grid_x[2 * i] = -1 + 2 * (px + 0.5f) / GRID;
            grid_x[2 * i + 1] = -1 + 2 * (py + 0.5f) / GRID;
            grid_y[i] = target(grid_x[2 * i], grid_x[2 * i + 1]);
        }

    sf_init_xavier_uniform(sf_params_add(&ctx, ps, "l1.weight", 2, s_w1), &rng);
    sf_params_add(&ctx, ps, "l1.bias", 1, s_b1);
    sf_init_xavier_uniform(sf_params_add(&ctx, ps, "l2.weight", 2, s_w2), &rng);
    sf_params_add(&ctx, ps, "l2.bias", 1, s_b1);
    sf_init_xavier_uniform(sf_params_add(&ctx, ps, "l3.weight", 2, s_w3), &rng);
    sf_params_add(&ctx, ps, "l3.bias", 1, s_b3);
    if (ctx.result != SF_OK) { fprintf(stderr, "setup failed: %s\n", ctx.message); return 1; }

    /* the trainer owns the tape, Adam and the step loop; zeroed options are the defaults */
    memset(&to, 0, sizeof to);
    to.params = ps;
    to.batch = full_batch;
    to.loss = mse_loss;
    to.progress = show_progress;
    to.user = &pb;
    to.steps_per_epoch = 1;
    to.batch_size = N_TRAIN;
    to.max_steps = STEPS;
    to.adam.lr = 3e-3f;
    to.log = write_log;          /* one JSON line every 10 steps: shapeflow plot draws it */
    to.log_user = fopen("build/01_autograd_mlp.jsonl", "w");
    to.log_every = 10;
    if (!to.log_user) to.log = NULL;
    printf("01_autograd_mlp: an MLP 2-%d-%d-1 (tanh) fits sin(pi x) cos(pi y) from %d samples, Adam lr %g\n",
           HIDDEN, HIDDEN, N_TRAIN, to.adam.lr);
    if (sf_trainer_init(&ctx, &tr, &to) != SF_OK || sf_trainer_run(&tr) != SF_OK) {
        fprintf(stderr, "training failed: %s\n", ctx.message);
        return 1;
    }
    sf_trainer_release(&tr);
    if (to.log_user) {
        fclose((FILE *)to.log_user);
        printf("  wrote build/01_autograd_mlp.jsonl (the training log; shapeflow plot FILE --logy -o loss.svg)\n");
    }

    sf_tape_init(&tape, &ctx);
    tape.no_grad = 1;               /* inference: nothing is recorded */
    sf_tape_reset(&tape);
    {
        sf_tensor *pred = mlp_forward(&tape, ps, sf_tape_from(&tape, 2, s_gx, grid_x));
        sf_tensor *mse = sf_mse(&tape, pred, sf_tape_from(&tape, 2, s_gy, grid_y));
        if (!mse) { fprintf(stderr, "evaluation failed: %s\n", ctx.message); return 1; }
        test_mse = mse->data[0];
        /* left: learned, right: target, through viridis over [-1, 1] */
        {
            static unsigned char rgb[GRID * 2 * GRID * 3];
            for (py = 0; py < GRID; py++)
                for (px = 0; px < 2 * GRID; px++) {
                    float v = px < GRID ? pred->data[(GRID - 1 - py) * GRID + px] : grid_y[(GRID - 1 - py) * GRID + px - GRID];
                    sf_colormap_viridis(0.5f * (v + 1), rgb + 3 * (py * 2 * GRID + px));
                }
            if (sf_png_write(&ctx, "build/01_autograd_mlp.png", 2 * GRID, GRID, 3, rgb, 0) == SF_OK)
                printf("  wrote build/01_autograd_mlp.png (learned | target)\n");
        }
    }
    printf("  held-out MSE on a %dx%d grid: %.5f (must be below %.3f)\n", GRID, GRID, test_mse, MAX_TEST_MSE);
    sf_tape_release(&tape);
    sf_params_free(ps);
    sf_context_release(&ctx);
    if (!(test_mse < MAX_TEST_MSE)) { printf("FAILED: the MLP did not learn the function\n"); return 1; }
    printf("ok\n");
    return 0;
}
