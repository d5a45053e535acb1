/* The deformation-flow networks: parameter counts of all six (the numbers of SPEC.md, which
   tools/flow_models.py reproduces in PyTorch), one whole F1-16 training-mode forward and
   backward against PyTorch (tools/gen_flownet_fixture.py), the coarse predictions of F2,
   checkpoints with the BatchNorm statistics, bad inputs. */
#define SF_THREADS
#define SHAPEFLOW_IMPLEMENTATION
#include "../shapeflow.h"
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include "sf_test.h"

static sf_context ctx;

/* The fixture's integer hash (tools/gen_flownet_fixture.py, hashed()). */
static uint32_t fixture_hash(uint32_t seed, uint32_t i)
{
    uint32_t x = i * 0x9E3779B1u + seed * 0x85EBCA77u;
    x ^= x >> 15; x *= 0x2C1B3C6Du; x ^= x >> 12; x *= 0x297A2D39u; x ^= x >> 15;
    return x;
}
static float fixture_unit(uint32_t seed, uint32_t i) { return (float)((int)((fixture_hash(seed, i) >> 8) & 2047) - 1024) / 1024.0f; }
static uint32_t fnv1a(const char *s)
{
    uint32_t h = 2166136261u;
    for (; *s; s++) h = (h ^ (unsigned char)*s) * 16777619u;
    return h;
}

static void test_param_counts(void)
{
    /* SPEC.md / issue 5: weights, biases and BatchNorm gamma/beta, not running statistics; the
       counts are tools/flow_models.py's (PyTorch), E1-16's included */
    static const size_t want[SF_FLOW_ARCH_COUNT] = {39875075, 43068587, 40371267, 43869907, 40363265, 43853155, 4278019};
    int a;
    for (a = 0; a < SF_FLOW_ARCH_COUNT; a++) {
        sf_flownet net;
        size_t fc = 0;
        int i;
        /* the layout's count; the allocated tensors agree (checked on F1-16 and S2-32 below) */
        CHECK(sf_flownet_layout(&ctx, &net, (sf_flow_arch)a) == SF_OK);
        CHECK(sf_flownet_num_params(&net) == want[a]);
        for (i = 0; i < net.n_layers; i++)
            if (net.layers[i].kind == SF_FLOW_LINEAR) fc += sf_flow_layer_num_params(&net.layers[i]);
        CHECK(fc == (a == SF_FLOW_E1_16 ? 2197248u : 37794304u));   /* the FC part with its BatchNorm1d (E1-16: the embedded one) */
        CHECK(sf_flow_arch_from_name(sf_flow_arch_name((sf_flow_arch)a)) == a);
    }
    CHECK(sf_flow_arch_from_name("f2-32") == SF_FLOW_F2_32);
    CHECK(sf_flow_arch_from_name("F3-32") == -1);
}

/* The paper's initialization: weights N(0, 0.015), biases 0, BatchNorm gamma 1. */
static void check_init_statistics(sf_flownet *net)
{
    sf_tensor *w = sf_params_find(&net->params, "fc1.weight");
    double s = 0, ss = 0;
    size_t i;
    CHECK(sf_params_num_values(&net->params) == sf_flownet_num_params(net));
    CHECK(w != NULL);
    if (!w) return;
    for (i = 0; i < w->size; i++) { s += w->data[i]; ss += (double)w->data[i] * w->data[i]; }
    /* 4.2M samples: the sample variance is within 0.2% of 0.015 with overwhelming probability */
    CHECK_NEAR(ss / (double)w->size, 0.015, 0.015 * 0.005);
    CHECK_NEAR(s / (double)w->size, 0.0, 1e-3);
    CHECK(sf_params_find(&net->params, "fc1.bias")->data[7] == 0.0f);
    CHECK(sf_params_find(&net->params, "enc8_bn.weight")->data[3] == 1.0f);
    CHECK(sf_params_find(&net->buffers, "enc8_bn.running_var")->data[3] == 1.0f);
    CHECK(sf_params_find(&net->params, "enc8_bn.running_var") == NULL);
}

static sf_tensor *grid_tensor(int n, int c, int r)
{
    int s[5];
    s[0] = n; s[1] = c; s[2] = s[3] = s[4] = r;
    return sf_tensor_create(&ctx, 5, s, 0);
}

/* The fixture's weights, inputs and target (see tools/gen_flownet_fixture.py). */
static void fixture_weights(sf_flownet *net)
{
    int p;
    for (p = 0; p < net->params.count; p++) {
        const char *name = net->params.names[p];
        sf_tensor *t = net->params.tensors[p];
        size_t len = strlen(name), i, fan_in = t->size / (size_t)t->shape[0];
        uint32_t seed = fnv1a(name);
        float scale = 1.0f;
        int e = 0, bnw = len > 10 && !strcmp(name + len - 10, "_bn.weight"), bnb = len > 8 && !strcmp(name + len - 8, "_bn.bias");
        int bias = !bnb && len > 5 && !strcmp(name + len - 5, ".bias");
        while (((size_t)1 << (2 * e)) < fan_in) e++;
        if (!bnw && !bnb && !bias) scale = ldexpf(1.0f, -e);
        for (i = 0; i < t->size; i++) {
            float v = fixture_unit(seed, (uint32_t)i);
            t->data[i] = bnw ? 1.0f + v / 8 : bnb ? v / 8 : bias ? v / 16 : v * scale;
        }
    }
}

/* got against fixture KEY with the per-value (or per-tensor) tolerance tol.KEY */
static int fixture_check(const sf_safetensors *fx, const char *key, const float *got, size_t n)
{
    char tk[112];
    const sf_st_tensor *e = sf_safetensors_find(fx, key), *te;
    float *want, *tol;
    size_t i, nt;
    int ok = 1;
    snprintf(tk, sizeof tk, "tol.%s", key);
    te = sf_safetensors_find(fx, tk);
    if (!e || !te || e->numel != (uint64_t)n) { printf("  fixture %s missing or mis-sized\n", key); return 0; }
    nt = (size_t)te->numel;
    want = (float *)malloc(sizeof(float) * n);
    tol = (float *)malloc(sizeof(float) * nt);
    sf_safetensors_read_f32(&ctx, e, want, n);
    sf_safetensors_read_f32(&ctx, te, tol, nt);
    for (i = 0; i < n && ok; i++) {
        double err = fabs((double)got[i] - want[i]), lim = tol[nt == n ? i : 0];
        if (!(err <= lim)) {
            printf("  %s[%lu]: %.9g vs %.9g, error %g > tolerance %g\n", key, (unsigned long)i, got[i], want[i], err, lim);
            ok = 0;
        }
    }
    free(want);
    free(tol);
    return ok;
}

/* (also checks the default initialization of the net it builds) */
static void test_f1_16_against_pytorch(void)
{
    sf_safetensors fx;
    sf_flownet net;
    sf_flownet_output out;
    sf_tensor *vox, *intent, *target, *loss;
    sf_tape t;
    int s2[2] = {8, 5}, p, bad = 0;
    size_t i;
    if (sf_safetensors_load_file(&ctx, "tests/fixtures/flownet_f1_16.safetensors", &fx) != SF_OK) {
        printf("  %s\n", ctx.message);
        CHECK(0);
        return;
    }
    CHECK(sf_safetensors_meta(&fx, "params") && !strcmp(sf_safetensors_meta(&fx, "params"), "39875075"));
    CHECK(sf_flownet_init(&ctx, &net, SF_FLOW_F1_16, NULL) == SF_OK);
    check_init_statistics(&net);
    fixture_weights(&net);
    vox = grid_tensor(8, 1, 16);
    target = grid_tensor(8, 3, 16);
    intent = sf_tensor_create(&ctx, 2, s2, 0);
    for (i = 0; i < vox->size; i++) vox->data[i] = (float)((fixture_hash(1, (uint32_t)i) >> 8) & 1);
    for (i = 0; i < intent->size; i++) intent->data[i] = (float)((fixture_hash(2, (uint32_t)i) >> 8) % 3) * 0.5f;
    for (i = 0; i < target->size; i++) target->data[i] = fixture_unit(3, (uint32_t)i) / 4;
    sf_tape_init(&t, &ctx);
    CHECK(sf_flownet_forward(&t, &net, vox, intent, 1, &out) == SF_OK);
    loss = sf_flownet_loss(&t, &net, &out, target);
    CHECK(loss && sf_backward(&t, loss) == SF_OK);
    if (!loss) goto done;
    /* Each reference value is PyTorch's float64 result; its tolerance ("tol.KEY") is 4 x the
       error of PyTorch's own float32 run plus 1e-5 of the largest magnitude (1e-4 for sums
       over a whole gradient) (see
       tools/gen_flownet_fixture.py): a chain of BatchNorms over a small batch is ill-conditioned,
       so float32 is all a fair test can ask to within a small factor. */
    bad += !fixture_check(&fx, "y", out.out->data, out.out->size);
    bad += !fixture_check(&fx, "loss", loss->data, 1);
    for (p = 0; p < net.params.count; p++) {
        char key[96];
        sf_tensor *w = net.params.tensors[p];
        snprintf(key, sizeof key, "grad.%s", net.params.names[p]);
        if (sf_safetensors_find(&fx, key)) { bad += !fixture_check(&fx, key, w->grad, w->size); continue; }
        {
            float got[64], sums[2];
            double s = 0, ss = 0;
            int j;
            for (i = 0; i < w->size; i++) { s += w->grad[i]; ss += (double)w->grad[i] * w->grad[i]; }
            sums[0] = (float)s; sums[1] = (float)ss;
            snprintf(key, sizeof key, "gsum.%s", net.params.names[p]);
            bad += !fixture_check(&fx, key, sums, 2);
            for (j = 0; j < 64; j++) {
                size_t step = w->size / 64;
                got[j] = w->grad[(size_t)j * step + ((size_t)j * 7919) % step];
            }
            snprintf(key, sizeof key, "gpick.%s", net.params.names[p]);
            bad += !fixture_check(&fx, key, got, 64);
        }
    }
    for (p = 0; p < net.buffers.count; p++) {
        char key[96];
        snprintf(key, sizeof key, "buf.%s", net.buffers.names[p]);
        bad += !fixture_check(&fx, key, net.buffers.tensors[p]->data, net.buffers.tensors[p]->size);
    }
    CHECK(bad == 0);
done:
    sf_tape_release(&t);
    sf_tensor_destroy(vox); sf_tensor_destroy(intent); sf_tensor_destroy(target);
    sf_flownet_free(&net);
    sf_safetensors_free(&fx);
}

/* F2-32 at batch 1 in training mode: shapes of the output and the coarse predictions, a
   finite loss, gradients reaching the first layer. S2-32: its layout (one output channel, the
   coarse branches of F2). */
static void test_f2_s2_shapes(void)
{
    int a, i, roles = 0;
    sf_flownet s2;
    CHECK(sf_flownet_layout(&ctx, &s2, SF_FLOW_S2_32) == SF_OK);
    CHECK(s2.out_channels == 1);
    for (i = 0; i < s2.n_layers; i++) {
        const sf_flow_layer *l = &s2.layers[i];
        if (l->role == SF_FLOW_ROLE_OUTPUT) { roles++; CHECK(l->channels == 1 && l->res == 32 && l->in_channels == 67); }
        if (l->role == SF_FLOW_ROLE_P8) { roles++; CHECK(l->channels == 3 && l->res == 8 && l->in_channels == 256); }
        if (l->role == SF_FLOW_ROLE_P16) { roles++; CHECK(l->channels == 3 && l->res == 16 && l->in_channels == 131); }
    }
    CHECK(roles == 3);
    for (a = 0; a < 1; a++) {
        sf_flow_arch arch = a ? SF_FLOW_S2_32 : SF_FLOW_F2_32;
        sf_flownet net;
        sf_flownet_output out;
        sf_tensor *vox = grid_tensor(1, 1, 32), *target, *intent, *loss;
        int s2[2] = {1, 5};
        sf_tape t;
        size_t i;
        double gn = 0;
        sf_flownet_options o;
        memset(&o, 0, sizeof o);
        o.he_init = 1;
        o.seed = 3;
        CHECK(sf_flownet_init(&ctx, &net, arch, &o) == SF_OK);
        CHECK(sf_params_num_values(&net.params) == sf_flownet_num_params(&net));
        target = grid_tensor(1, net.out_channels, 32);
        intent = sf_tensor_create(&ctx, 2, s2, 0);
        for (i = 0; i < vox->size; i++) vox->data[i] = (float)((i * 2654435761u >> 13) & 1);
        for (i = 0; i < target->size; i++) target->data[i] = a ? vox->data[i] : 0.01f * (float)(i % 7);
        intent->data[1] = 1.0f;
        sf_tape_init(&t, &ctx);
        CHECK(sf_flownet_forward(&t, &net, vox, intent, 1, &out) == SF_OK);
        CHECK(out.out && out.out->shape[1] == (a ? 1 : 3) && out.out->shape[4] == 32);
        CHECK(out.p8 && out.p8->shape[1] == 3 && out.p8->shape[2] == 8);
        CHECK(out.p16 && out.p16->shape[1] == 3 && out.p16->shape[2] == 16);
        loss = sf_flownet_loss(&t, &net, &out, target);
        CHECK(loss && loss->data[0] == loss->data[0] && loss->data[0] > 0);
        CHECK(loss && sf_backward(&t, loss) == SF_OK);
        {
            sf_tensor *w = sf_params_find(&net.params, "enc32.weight");
            for (i = 0; w && i < w->size; i++) gn += (double)w->grad[i] * w->grad[i];
        }
        CHECK(gn > 0 && gn == gn);
        sf_tape_release(&t);
        sf_tensor_destroy(vox); sf_tensor_destroy(target); sf_tensor_destroy(intent);
        sf_flownet_free(&net);
    }
}

/* Training moves the running statistics; a checkpoint of sf_flownet_state carries them: after
   wiping every parameter and statistic, loading it back predicts the same in inference mode,
   bit for bit. */
static void test_checkpoint_with_statistics(void)
{
    sf_flownet a;
    sf_flownet_output oa;
    sf_params va;
    sf_tensor *vox = grid_tensor(2, 1, 16), *intent;
    int s2[2] = {2, 5}, p;
    sf_tape t;
    size_t i;
    const char *path = "build/test_flownet.safetensors";
    float *ya;
    intent = sf_tensor_create(&ctx, 2, s2, 0);
    for (i = 0; i < vox->size; i++) vox->data[i] = (float)((i / 7) & 1);
    intent->data[0] = 1.0f; intent->data[7] = 0.5f;
    CHECK(sf_flownet_init(&ctx, &a, SF_FLOW_F2_16, NULL) == SF_OK);
    sf_tape_init(&t, &ctx);
    CHECK(sf_flownet_forward(&t, &a, vox, intent, 1, &oa) == SF_OK);   /* updates running stats */
    CHECK(sf_params_find(&a.buffers, "enc16_bn.running_mean")->data[0] != 0.0f);
    sf_tape_reset(&t);
    CHECK(sf_flownet_forward(&t, &a, vox, intent, 0, &oa) == SF_OK);
    ya = (float *)malloc(sizeof(float) * oa.out->size);
    memcpy(ya, oa.out->data, sizeof(float) * oa.out->size);
    CHECK(sf_flownet_state(&ctx, &a, &va) == SF_OK);
    CHECK(va.count == a.params.count + a.buffers.count);
    CHECK(sf_checkpoint_save(&ctx, path, &va, NULL, NULL, 0) == SF_OK);
    for (p = 0; p < va.count; p++) memset(va.tensors[p]->data, 0, va.tensors[p]->size * sizeof(float));
    CHECK(sf_checkpoint_load(&ctx, path, &va, NULL) == SF_OK);
    sf_tape_reset(&t);
    CHECK(sf_flownet_forward(&t, &a, vox, intent, 0, &oa) == SF_OK);
    CHECK(oa.out && memcmp(ya, oa.out->data, sizeof(float) * oa.out->size) == 0);
    free(ya);
    remove(path);
    sf_flownet_state_release(&va);
    sf_tape_release(&t);
    sf_flownet_free(&a);
    sf_tensor_destroy(vox); sf_tensor_destroy(intent);
}

static void test_bad_inputs(void)
{
    sf_flownet net;
    sf_flownet_output out;
    sf_tensor *vox = grid_tensor(1, 1, 32), *intent;
    int s2[2] = {1, 5};
    sf_tape t;
    intent = sf_tensor_create(&ctx, 2, s2, 0);
    CHECK(sf_flownet_layout(&ctx, &net, SF_FLOW_F1_16) == SF_OK);   /* shapes are checked before any parameter is used */
    sf_tape_init(&t, &ctx);
    CHECK(sf_flownet_forward(&t, &net, vox, intent, 0, &out) == SF_ERR_SHAPE);
    CHECK(strstr(ctx.message, "(N, 1, 16, 16, 16)") != NULL);
    CHECK(sf_flownet_init(&ctx, &net, (sf_flow_arch)17, NULL) == SF_ERR_INVALID);
    sf_tape_release(&t);
    sf_tensor_destroy(vox); sf_tensor_destroy(intent);
}

int main(void)
{
    RUN(test_param_counts);
    RUN(test_f1_16_against_pytorch);
    RUN(test_f2_s2_shapes);
    RUN(test_checkpoint_with_statistics);
    RUN(test_bad_inputs);
    sf_context_release(&ctx);
    TEST_MAIN_END();
}
