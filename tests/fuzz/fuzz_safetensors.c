/* libFuzzer target: the safetensors reader (header JSON, offsets, dtypes), checkpoint load,
   a trainer's resume (trainer.* metadata) and flow files (tensor "flow", metadata lo / hi / basis). */
#define SHAPEFLOW_IMPLEMENTATION
#include "../../shapeflow.h"

static sf_result fuzz_batch(void *user, sf_context *ctx, const sf_train_batch *b) { (void)user; (void)ctx; (void)b; return SF_OK; }
static sf_tensor *fuzz_loss(void *user, sf_tape *t, const sf_train_batch *b, sf_train_metrics *m) { (void)user; (void)t; (void)b; (void)m; return NULL; }

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size)
{
    sf_context ctx = {SF_OK, {0}, NULL, NULL, NULL, 0, NULL, NULL, 0, 0};
    sf_safetensors st;
    if (sf_safetensors_parse(&ctx, data, size, &st) == SF_OK) {
        int i;
        for (i = 0; i < st.n_tensors; i++) {
            size_t n = (size_t)st.tensors[i].numel;
            float *v = n < (1u << 20) ? (float *)malloc(sizeof(float) * (n + 1)) : NULL;
            if (v) { sf_safetensors_read_f32(&ctx, &st.tensors[i], v, n); free(v); }
        }
        sf_safetensors_free(&st);
    }
    {
        sf_params ps;
        int shape[2] = {2, 3};
        memset(&ps, 0, sizeof ps);
        sf_params_add(&ctx, &ps, "weight", 2, shape);
        sf_checkpoint_load_memory(&ctx, data, size, &ps, NULL);
        {
            sf_trainer tr;
            sf_trainer_options o;
            memset(&o, 0, sizeof o);
            o.params = &ps;
            o.batch = fuzz_batch;
            o.loss = fuzz_loss;
            o.steps_per_epoch = 4;
            o.max_steps = 1;
            if (sf_trainer_init(&ctx, &tr, &o) == SF_OK) {
                sf_trainer_load_memory(&tr, data, size, "fuzz");
                sf_trainer_release(&tr);
            }
        }
        sf_params_free(&ps);
    }
    {
        /* as a flow file: a loaded flow must deform points without trouble */
        sf_flow_field f;
        if (sf_flow_field_load_memory(&ctx, data, size, "fuzz", &f) == SF_OK) {
            float p[9] = {0, 0, 0, 1, 1, 1, -1e30f, 5, 1e30f}, q[9];
            int k;
            for (k = 0; k < 3; k++) p[k] = 0.5f * (f.cube.lo[k] + f.cube.hi[k]);
            if (sf_ffd_apply(&ctx, &f, p, 3, q) != SF_OK) __builtin_trap();
            sf_flow_field_free(&f);
        }
    }
    sf_context_release(&ctx);
    return 0;
}
