/* 06_conv3d: a tiny 3D convolutional network tells three kinds of blobs apart in 16^3 voxel
   grids made in code: a ball, a box and a rod (random size, position and axis). Two 3^3
   convolutions with BatchNorm and LeakyReLU(0.2), 2x2x2 max pooling after each, a linear
   layer to 3 logits, cross-entropy, Adam. Reports the accuracy on 300 fresh grids, writes
   the first test grid's voxels colored by the predicted class to build/06_conv3d.ply, and
   fails unless it learned (accuracy at least 90%).
       cc -std=c99 -O2 examples/06_conv3d.c -lm -o conv3d && ./conv3d                            */
#define SHAPEFLOW_IMPLEMENTATION
#include "../shapeflow.h"
#include <math.h>
#include <stdlib.h>
#include <string.h>
#include <stdio.h>

#define R 16
#define BATCH 16
#define STEPS 150
#define N_TEST 300

/* one grid of a random blob of class cls: 0 ball, 1 box, 2 rod */
static void make_blob(float *v, int cls, sf_rng *rng)
{
    float c[3], s = 2.5f + 2.0f * sf_rng_uniform(rng);
    int axis = (int)sf_rng_below(rng, 3), d, h, w, a;
    for (a = 0; a < 3; a++) c[a] = 5.0f + 6.0f * sf_rng_uniform(rng);
    for (d = 0; d < R; d++)
        for (h = 0; h < R; h++)
            for (w = 0; w < R; w++) {
                float p[3], in = 0;
                p[0] = d + 0.5f - c[0]; p[1] = h + 0.5f - c[1]; p[2] = w + 0.5f - c[2];
                if (cls == 0) in = p[0] * p[0] + p[1] * p[1] + p[2] * p[2] <= s * s;
                else if (cls == 1) in = fabsf(p[0]) <= s * 0.8f && fabsf(p[1]) <= s * 0.8f && fabsf(p[2]) <= s * 0.8f;
                else {
                    /* a rod: long along one axis, thin across */
                    float r2 = 0;
                    for (a = 0; a < 3; a++) if (a != axis) r2 += p[a] * p[a];
                    in = r2 <= 1.3f * 1.3f && fabsf(p[axis]) <= 2.0f * s;
                }
                v[(d * R + h) * R + w] = in;
            }
}

typedef struct model {
    sf_params ps, stats;
    sf_tensor *w1, *b1, *g1, *be1, *m1, *v1, *w2, *b2, *g2, *be2, *m2, *v2, *wf, *bf;
} model;

static sf_tensor *stat(sf_context *ctx, sf_params *ps, const char *name, int c, float value)
{
    sf_tensor *t = sf_params_add(ctx, ps, name, 1, &c);
    if (t) { sf_init_constant(t, value); t->requires_grad = 0; }
    return t;
}

static void model_init(sf_context *ctx, model *m, sf_rng *rng)
{
    int s1[5] = {8, 1, 3, 3, 3}, s2[5] = {16, 8, 3, 3, 3}, sf[2] = {3, 16 * 4 * 4 * 4}, c8 = 8, c16 = 16, c3 = 3;
    memset(m, 0, sizeof *m);
    sf_init_he_normal(m->w1 = sf_params_add(ctx, &m->ps, "conv1.weight", 5, s1), rng);
    m->b1 = sf_params_add(ctx, &m->ps, "conv1.bias", 1, &c8);
    sf_init_constant(m->g1 = sf_params_add(ctx, &m->ps, "bn1.weight", 1, &c8), 1.0f);
    m->be1 = sf_params_add(ctx, &m->ps, "bn1.bias", 1, &c8);
    sf_init_he_normal(m->w2 = sf_params_add(ctx, &m->ps, "conv2.weight", 5, s2), rng);
    m->b2 = sf_params_add(ctx, &m->ps, "conv2.bias", 1, &c16);
    sf_init_constant(m->g2 = sf_params_add(ctx, &m->ps, "bn2.weight", 1, &c16), 1.0f);
    m->be2 = sf_params_add(ctx, &m->ps, "bn2.bias", 1, &c16);
    sf_init_xavier_uniform(m->wf = sf_params_add(ctx, &m->ps, "fc.weight", 2, sf), rng);
    m->bf = sf_params_add(ctx, &m->ps, "fc.bias", 1, &c3);
    m->m1 = stat(ctx, &m->stats, "bn1.running_mean", 8, 0.0f); m->v1 = stat(ctx, &m->stats, "bn1.running_var", 8, 1.0f);
    m->m2 = stat(ctx, &m->stats, "bn2.running_mean", 16, 0.0f); m->v2 = stat(ctx, &m->stats, "bn2.running_var", 16, 1.0f);
}

/* (N, 1, 16, 16, 16) -> conv 1->8, BN, LReLU, pool -> conv 8->16, BN, LReLU, pool -> (N, 3) logits */
static sf_tensor *forward(sf_tape *t, model *m, sf_tensor *x, int training)
{
    sf_batchnorm_options bo;
    int flat[2];
    memset(&bo, 0, sizeof bo);
    bo.training = training;
    x = sf_max_pool3d(t, sf_leaky_relu(t, sf_batchnorm(t, sf_conv3d(t, x, m->w1, m->b1), m->g1, m->be1, m->m1, m->v1, &bo), 0.2f));
    x = sf_max_pool3d(t, sf_leaky_relu(t, sf_batchnorm(t, sf_conv3d(t, x, m->w2, m->b2), m->g2, m->be2, m->m2, m->v2, &bo), 0.2f));
    flat[0] = x ? x->shape[0] : 0; flat[1] = 16 * 4 * 4 * 4;
    return sf_linear(t, sf_reshape(t, x, 2, flat), m->wf, m->bf);
}

static int argmax3(const float *p) { return p[1] > p[0] ? (p[2] > p[1] ? 2 : 1) : (p[2] > p[0] ? 2 : 0); }

int main(void)
{
    sf_context ctx = {0};
    sf_rng rng;
    model m;
    sf_optimizer opt;
    sf_adam_options ao;
    sf_tape t;
    int step, i, correct = 0, label[N_TEST];
    int sx[5] = {BATCH, 1, R, R, R}, so[2] = {BATCH, 3}, stx[5] = {N_TEST, 1, R, R, R};
    static float grids[N_TEST * R * R * R], onehot[BATCH * 3];
    static const char *names[3] = {"ball", "box", "rod"};
    sf_rng_seed(&rng, 2024, 4);
    model_init(&ctx, &m, &rng);
    memset(&ao, 0, sizeof ao);
    ao.lr = 3e-3f;
    if (ctx.result != SF_OK || sf_optimizer_init_adam(&ctx, &opt, &m.ps, &ao) != SF_OK) { printf("setup failed: %s\n", ctx.message); return 1; }
    sf_tape_init(&t, &ctx);
    printf("06_conv3d: a 3D CNN tells balls, boxes and rods apart in %d^3 voxel grids (%lu parameters)\n",
           R, (unsigned long)sf_params_num_values(&m.ps));
    for (step = 1; step <= STEPS; step++) {
        sf_tensor *x, *y, *loss;
        sf_tape_reset(&t);
        memset(onehot, 0, sizeof onehot);
        for (i = 0; i < BATCH; i++) {
            int cls = (int)sf_rng_below(&rng, 3);
            make_blob(grids + (size_t)i * R * R * R, cls, &rng);
            onehot[i * 3 + cls] = 1.0f;
        }
        x = sf_tape_from(&t, 5, sx, grids);
        y = forward(&t, &m, x, 1);
        /* cross-entropy: -mean over the batch of the log-probability of the true class */
        loss = sf_scale(&t, sf_sum(&t, sf_mul(&t, sf_log_softmax(&t, y, 1, 1.0f), sf_tape_from(&t, 2, so, onehot))), -1.0f / BATCH);
        sf_params_zero_grad(&m.ps);
        if (!loss || sf_backward(&t, loss) != SF_OK) { printf("step %d failed: %s\n", step, ctx.message); return 1; }
        sf_optimizer_step(&opt);
        if (step % 30 == 0) printf("  step %3d  cross-entropy %.4f\n", step, loss->data[0]);
    }
    /* test on fresh grids, BatchNorm with its running statistics */
    for (i = 0; i < N_TEST; i++) {
        label[i] = (int)sf_rng_below(&rng, 3);
        make_blob(grids + (size_t)i * R * R * R, label[i], &rng);
    }
    sf_tape_reset(&t);
    t.no_grad = 1;
    {
        sf_tensor *y = forward(&t, &m, sf_tape_from(&t, 5, stx, grids), 0);
        sf_mesh pts;
        int n = 0, k;
        if (!y) { printf("test failed: %s\n", ctx.message); return 1; }
        for (i = 0; i < N_TEST; i++) correct += argmax3(y->data + 3 * i) == label[i];
        printf("  accuracy %.1f%% (%d of %d fresh grids)\n", 100.0 * correct / N_TEST, correct, N_TEST);
        /* the first test grid's voxels as points, colored by the predicted class */
        for (k = 0; k < R * R * R; k++) n += grids[k] > 0;
        if (sf_mesh_alloc(&ctx, &pts, n, 0, 0, 1) == SF_OK) {
            static const unsigned char palette[3][3] = {{230, 80, 60}, {60, 140, 230}, {90, 200, 90}};
            int c = argmax3(y->data), j = 0;
            for (k = 0; k < R * R * R; k++)
                if (grids[k] > 0) {
                    pts.positions[3 * j] = (float)(k / (R * R)); pts.positions[3 * j + 1] = (float)(k / R % R); pts.positions[3 * j + 2] = (float)(k % R);
                    memcpy(pts.colors + 4 * j, palette[c], 3);
                    pts.colors[4 * j + 3] = 255;
                    j++;
                }
            if (sf_mesh_save(&ctx, "build/06_conv3d.ply", &pts, NULL) == SF_OK)
                printf("  wrote build/06_conv3d.ply (a %s, predicted %s)\n", names[label[0]], names[c]);
            sf_mesh_free(&pts);
        }
    }
    sf_tape_release(&t);
    sf_optimizer_release(&opt);
    sf_params_free(&m.ps);
    sf_params_free(&m.stats);
    sf_context_release(&ctx);
    if (correct < N_TEST * 9 / 10) { printf("FAILED: the network did not learn (accuracy below 90%%)\n"); return 1; }
    return 0;
}
