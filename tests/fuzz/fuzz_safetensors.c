/* libFuzzer target: the safetensors reader (header JSON, offsets, dtypes), checkpoint load and
   flow files (tensor "flow", metadata lo / hi / basis). */
#define SHAPEFLOW_IMPLEMENTATION
#include "../../shapeflow.h"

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
