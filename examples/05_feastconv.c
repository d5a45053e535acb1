/* 05_feastconv: a small FeaStConv network (9 attention heads, as in the matching paper)
   segments a shape into its parts. The shape is a "peanut" built in code; the labels are its
   two lobes and the neck between them. Inputs per vertex: position and normal (6 channels).
   Trains with Adam, reports the accuracy on every vertex, writes the predicted segmentation
   as build/05_feastconv.ply, and fails unless it learned (accuracy above 95%).
       cc -std=c99 -O2 examples/05_feastconv.c -lm -o feast && ./feast                        */
#define SHAPEFLOW_IMPLEMENTATION
#include "../shapeflow.h"
#include <math.h>
#include <stdlib.h>
#include <string.h>
#include <stdio.h>

#define RINGS 36
#define SEGS 40
#define HEADS 9
#define WIDTH 32
#define STEPS 300

#include "example_shapes.h"

/* one FeaStConv layer's parameters, PyG layout */
static void add_layer(sf_context *ctx, sf_params *ps, const char *name, int in, int out, sf_rng *rng)
{
    char key[64];
    int sw[2], su[2], sc[1], sb[1];
    sw[0] = HEADS * out; sw[1] = in; su[0] = HEADS; su[1] = in; sc[0] = HEADS; sb[0] = out;
    snprintf(key, sizeof key, "%s.w", name); sf_init_xavier_uniform(sf_params_add(ctx, ps, key, 2, sw), rng);
    snprintf(key, sizeof key, "%s.u", name); sf_init_normal(sf_params_add(ctx, ps, key, 2, su), rng, 0, 0.1f);
    snprintf(key, sizeof key, "%s.c", name); sf_init_normal(sf_params_add(ctx, ps, key, 1, sc), rng, 0, 0.1f);
    snprintf(key, sizeof key, "%s.b", name); sf_params_add(ctx, ps, key, 1, sb);
}

static sf_tensor *layer(sf_tape *t, sf_params *ps, const char *name, sf_tensor *x, const sf_graph *g)
{
    char kw[64], ku[64], kc[64], kb[64];
    snprintf(kw, sizeof kw, "%s.w", name); snprintf(ku, sizeof ku, "%s.u", name);
    snprintf(kc, sizeof kc, "%s.c", name); snprintf(kb, sizeof kb, "%s.b", name);
    return sf_feastconv(t, x, g, sf_params_find(ps, kw), sf_params_find(ps, ku), sf_params_find(ps, kc), sf_params_find(ps, kb));
}

/* (V, 6) -> FeaStConv 6->32, ELU -> FeaStConv 32->32, ELU -> FeaStConv 32->3 -> logits (V, 3) */
static sf_tensor *network(sf_tape *t, sf_params *ps, sf_tensor *x, const sf_graph *g)
{
    sf_tensor *h = sf_elu(t, layer(t, ps, "conv1", x, g), 1.0f);
    h = sf_elu(t, layer(t, ps, "conv2", h, g), 1.0f);
    return layer(t, ps, "conv3", h, g);
}

int main(void)
{
    sf_context ctx = {SF_OK, {0}, NULL, NULL, NULL, 0, NULL, NULL, 0, 0};
    sf_mesh m;
    sf_graph g;
    sf_params ps = {0, 0, NULL, NULL};
    sf_optimizer opt;
    sf_adam_options ao;
    sf_tape tape;
    sf_rng rng;
    float *feat, *onehot;
    int32_t *label;
    int i, k, step, nv, correct = 0, sx[2], sy[2];
    const unsigned char palette[3][3] = {{230, 90, 70}, {240, 220, 90}, {70, 120, 230}};
    if (!make_peanut(&ctx, &m, RINGS, SEGS) || sf_mesh_compute_normals(&ctx, &m) != SF_OK || sf_mesh_graph(&ctx, &m, &g) != SF_OK) {
        fprintf(stderr, "failed: %s\n", ctx.message);
        return 1;
    }
    nv = m.n_vertices;
    feat = (float *)malloc(sizeof(float) * 6 * (size_t)nv);
    onehot = (float *)calloc(3 * (size_t)nv, sizeof(float));
    label = (int32_t *)malloc(sizeof(int32_t) * (size_t)nv);
    for (i = 0; i < nv; i++) {
        float x = m.positions[3 * i];
        for (k = 0; k < 3; k++) { feat[6 * i + k] = m.positions[3 * i + k]; feat[6 * i + 3 + k] = m.normals[3 * i + k]; }
        label[i] = x < -0.6f ? 0 : x > 0.6f ? 2 : 1;          /* lobe, neck, lobe */
        onehot[3 * i + label[i]] = 1.0f;
    }
    sf_rng_seed(&rng, 3, 0);
    add_layer(&ctx, &ps, "conv1", 6, WIDTH, &rng);
    add_layer(&ctx, &ps, "conv2", WIDTH, WIDTH, &rng);
    add_layer(&ctx, &ps, "conv3", WIDTH, 3, &rng);
    memset(&ao, 0, sizeof ao);
    ao.lr = 1e-2f;
    sf_optimizer_init_adam(&ctx, &opt, &ps, &ao);
    sf_tape_init(&tape, &ctx);
    sx[0] = nv; sx[1] = 6; sy[0] = nv; sy[1] = 3;
    printf("05_feastconv: 3 FeaStConv layers (%d heads, width %d) segment a %d-vertex peanut into lobe / neck / lobe\n",
           HEADS, WIDTH, nv);
    printf("  %lu parameters, inputs: position and normal per vertex\n", (unsigned long)sf_params_num_values(&ps));
    for (step = 1; step <= STEPS; step++) {
        sf_tensor *logits, *loss;
        sf_tape_reset(&tape);
        logits = network(&tape, &ps, sf_tape_from(&tape, 2, sx, feat), &g);
        /* cross-entropy = -mean(onehot * log_softmax) * 3 (mean over V*3 entries) */
        loss = sf_scale(&tape, sf_mean(&tape, sf_mul(&tape, sf_log_softmax(&tape, logits, 1, 1.0f), sf_tape_from(&tape, 2, sy, onehot))), -3.0f);
        sf_params_zero_grad(&ps);
        if (sf_backward(&tape, loss) != SF_OK) { fprintf(stderr, "failed: %s\n", ctx.message); return 1; }
        sf_clip_grad_norm(&ps, 5.0f);
        sf_optimizer_step(&opt);
        if (step == 1 || step % 50 == 0) printf("  step %3d  cross-entropy %.4f\n", step, loss->data[0]);
    }
    tape.no_grad = 1;
    sf_tape_reset(&tape);
    {
        sf_tensor *logits = network(&tape, &ps, sf_tape_from(&tape, 2, sx, feat), &g);
        m.colors = (unsigned char *)malloc(4 * (size_t)nv);
        for (i = 0; i < nv; i++) {
            const float *l = logits->data + 3 * i;
            int best = l[1] > l[0] ? 1 : 0;
            if (l[2] > l[best]) best = 2;
            correct += best == label[i];
            for (k = 0; k < 3; k++) m.colors[4 * i + k] = palette[best][k];
            m.colors[4 * i + 3] = 255;
        }
    }
    printf("  accuracy %.1f%% (%d of %d vertices)\n", 100.0 * correct / nv, correct, nv);
    if (sf_mesh_save(&ctx, "build/05_feastconv.ply", &m, NULL) == SF_OK) printf("  wrote build/05_feastconv.ply (predicted parts as colors)\n");
    sf_tape_release(&tape);
    sf_optimizer_release(&opt);
    sf_params_free(&ps);
    sf_graph_free(&g);
    sf_mesh_free(&m);
    free(feat); free(onehot); free(label);
    sf_context_release(&ctx);
    if (correct < 0.95 * nv) { printf("FAILED: the network did not learn the segmentation\n"); return 1; }
    printf("ok\n");
    return 0;
}
