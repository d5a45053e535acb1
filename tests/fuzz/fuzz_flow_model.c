/* libFuzzer target: flow model files (sf_flow_model_load_memory: the safetensors container, the
   metadata checks, every tensor's name, dtype and shape against the architecture before anything
   is allocated, then the load). */
#define SHAPEFLOW_IMPLEMENTATION
#include "../../shapeflow.h"

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size)
{
    sf_context ctx = {SF_OK, {0}, NULL, NULL, NULL, 0, NULL, NULL, 0, 0};
    sf_flow_model m;
    if (sf_flow_model_load_memory(&ctx, data, size, "fuzz", 0, &m) == SF_OK) sf_flow_model_free(&m);
    sf_context_release(&ctx);
    return 0;
}
