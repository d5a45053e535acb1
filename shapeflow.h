/* shapeflow.h - learning on 3D shapes, in one header.              public domain / MIT, see LICENSE

   WHAT
     A tensor core with reverse-mode autodiff, optimizers and safetensors checkpoints, growing into
     the two systems of SPEC.md: semantic deformation flows (3D CNN + free-form deformation) and
     deformation-guided shape matching (geodesic patches + FeaStConv). libc and libm only.

   HOW TO USE
     In exactly one C or C++ file:
         #define SHAPEFLOW_IMPLEMENTATION
         #include "shapeflow.h"
     Everywhere else just #include "shapeflow.h". Compile with -lm (and -lpthread with SF_THREADS).

   CONFIGURATION (define before the implementation include)
     SHAPEFLOW_STATIC   all public functions become static (SFDEF), for a private copy per file
     SF_MALLOC(n), SF_REALLOC(p, n), SF_FREE(p)   allocator hooks (default: malloc/realloc/free)
     SF_ASSERT(x)       internal invariants (default: assert); never used for bad input
     SF_NO_STDIO        no file I/O; every reader still reads memory, every writer a callback
     SF_NO_SIMD         scalar code only (the SIMD paths give the same results within rounding)
     SF_THREADS         a built-in pthread pool (sf_thread_pool) that plugs into the context
     SF_NO_TRAINING     drop optimizers, the gradient checker and the training loop (inference-only builds)
     SF_NO_FLOW         drop the deformation-flow networks (F1/F2/S1/S2)
     SF_NO_DATASETS     drop the procedural shapes and the flow dataset generator
     SF_NO_PICTURES     drop the PNG writer, the rasterizer, the SVG plots and the color maps

   CONVENTIONS
     * Every fallible function returns sf_result (SF_OK == 0) or NULL, and leaves a one-line
       message in the caller-owned sf_context: `sf_context ctx = {0};` is a valid context.
     * Options structs are valid when zeroed: a field left at 0 takes its documented default.
     * No global or static mutable state: one context per thread, as many as you like.
     * Tensors are float32, contiguous row-major, up to 5 dimensions. Shapes are written in
       comments the way llm.c does: (N, C, D, H, W).
     * Random numbers come from sf_rng (PCG32, XSH-RR 64/32, O'Neill 2014): the same seed gives
       the same integer stream on every platform.

   A TOUR
     sf_context ctx = {0};
     sf_params params = {0};                        // named, persistent leaf tensors with grads
     int ws[2] = {1, 2}; int bs[1] = {1};
     sf_tensor *w = sf_params_add(&ctx, &params, "w", 2, ws);
     sf_tensor *b = sf_params_add(&ctx, &params, "b", 1, bs);
     sf_optimizer opt; sf_adam_options ao = {0}; ao.lr = 1e-2f;
     sf_optimizer_init_adam(&ctx, &opt, &params, &ao);
     sf_tape tape; sf_tape_init(&tape, &ctx);     // activations live in the tape's arena
     for (step = 0; step < 100; step++) {
         sf_tape_reset(&tape);                      // no malloc once warmed up
         sf_tensor *x = sf_tape_from(&tape, 2, xshape, xdata);     // (N, 2)
         sf_tensor *y = sf_linear(&tape, x, w, b);                 // (N, 1)
         sf_tensor *loss = sf_mse(&tape, y, target);
         sf_params_zero_grad(&params);
         if (sf_backward(&tape, loss) != SF_OK) puts(ctx.message);
         sf_optimizer_step(&opt);
     }
     sf_checkpoint_save(&ctx, "model.safetensors", &params, &opt, NULL, 0);

   SECTIONS (search for the banner "=== name ===")
     base (results, allocation, RNG, threads) -> tensor & autograd -> layers (linear and
     activations; conv3d, pooling, un-pooling, batchnorm; FeaStConv and patch pooling) ->
     optimizers & checkpoints -> mesh -> geodesics & patches -> voxels, FFD, flow fitting, ray
     casting, marching cubes -> flow networks -> training (sf_trainer) -> datasets (procedural
     shapes with semantic attributes, the flow dataset and its shards, corruptions) -> pictures
     (PNG, rasterizer, SVG plots, color maps). The matching networks come next, before training.

   VOXELS AND FREE-FORM DEFORMATION
     sf_voxelize_options vo = {0}; vo.res = 32; vo.fill = 1;
     sf_voxel_grid g; sf_voxelize_mesh(&ctx, &mesh, &vo, &g);   // g.cube: the shape cube
     sf_flow_field f; sf_flow_field_alloc(&ctx, &f, 32, &g.cube, SF_FFD_BSPLINE);
     sf_ffd_fit(&ctx, &f, rest_points, deformed_points, n, NULL, &report);   // Eq. 2
     sf_ffd_apply_mesh(&ctx, &f, &other_mesh);                  // deform any shape in the cube

   A TRAINING LOOP (any model: you give a batch source and a loss, it does the rest)
     sf_trainer_options to = {0};
     to.params = &ps; to.batch = my_batch; to.loss = my_loss; to.validate = my_val; to.user = &data;
     to.steps_per_epoch = 100; to.max_epochs = 20; to.adam.lr = 1e-3f; to.clip_norm = 1.0f;
     to.checkpoint_path = "last.safetensors"; to.best_path = "best.safetensors"; to.resume = 1;
     sf_trainer tr; sf_trainer_init(&ctx, &tr, &to); sf_trainer_run(&tr); sf_trainer_release(&tr);
     // data-parallel: set ctx.allreduce (examples/06_data_parallel_mpi.c does it on MPI)

   THE FLOW DATASET (procedural shapes, five semantic attributes a category, fitted targets)
     sf_shape_params base, more; sf_mesh m = {0};
     sf_flow_base_shape(&ctx, seed, SF_SHAPE_CAR, shape_id, &base);
     sf_shape_at_level(&ctx, &base, 1, 4.0f, &more);            // "sporty", level 4 of 0..5
     sf_shape_build(&ctx, &more, &m, NULL);                     // same topology at every level
     sf_flow_data_options fo = {0}; fo.res = 32; fo.augment = 7;
     sf_flow_samples s = {0}; sf_flow_samples_add_shape(&ctx, &s, &fo, SF_SHAPE_CAR, shape_id);
     sf_flow_samples_write(&ctx, "car.safetensors", &s, SF_FFD_BSPLINE);   // a shard
     sf_flow_shard sh; sf_flow_shard_load(&ctx, "car.safetensors", &sh);
     sf_flow_shard_sample(&ctx, &sh, i, voxels, intention, flow);   // what a network sees

   PICTURES
     sf_render_options ro = {0}; ro.width = 800; ro.height = 600;    // 3/4 view, framed
     sf_image img; sf_render(&ctx, &mesh, &ro, &img); sf_image_save_png(&ctx, "m.png", &img);

   A FLOW NETWORK
     sf_flownet net; sf_flownet_output out;
     sf_flownet_init(&ctx, &net, SF_FLOW_F2_32, NULL);        // 43,869,907 parameters
     sf_flownet_forward(&tape, &net, voxels, intentions, 1, &out);   // (N,1,32,32,32), (N,5)
     sf_tensor *loss = sf_flownet_loss(&tape, &net, &out, target_flow);   // (N,3,32,32,32)
*/
#ifndef SHAPEFLOW_H
#define SHAPEFLOW_H

#include <signal.h>   /* sig_atomic_t, for the trainer's stop flag */
#include <stddef.h>
#include <stdint.h>

#ifdef SHAPEFLOW_STATIC
#if defined(__GNUC__) || defined(__clang__)
#define SFDEF static __attribute__((unused))
#else
#define SFDEF static
#endif
#else
#ifdef __cplusplus
#define SFDEF extern "C"
#else
#define SFDEF extern
#endif
#endif

#define SF_VERSION "0.1.0"

/* ============================================================================================== */
/* === base: results, allocation, RNG, threads ================================================== */
/* ============================================================================================== */

typedef enum sf_result {
    SF_OK = 0,
    SF_ERR_INVALID,     /* a bad argument: NULL where a value is needed, negative size, ... */
    SF_ERR_NOMEM,       /* allocation failed, or a size computation would overflow */
    SF_ERR_IO,          /* a file could not be opened, read or written */
    SF_ERR_FORMAT,      /* malformed input data (file contents, JSON header, ...) */
    SF_ERR_SHAPE,       /* tensor shapes that do not fit together */
    SF_ERR_RANGE,       /* an index or value outside its allowed range */
    SF_ERR_UNSUPPORTED  /* well-formed but not supported (a dtype, a size limit) */
} sf_result;

SFDEF const char *sf_result_name(sf_result r); /* "SF_ERR_FORMAT", ... */

/* Work splitting. The library cuts work into n_tasks independent tasks (the cut depends on the
   problem size only, never on the number of threads, so results are the same for any thread
   count) and hands them to parallel_for, which must call fn(arg, i) once for every i in
   [0, n_tasks), in any order, on any threads, and return when all are done. */
typedef void (*sf_task_fn)(void *arg, int task);
typedef void (*sf_parallel_for_fn)(void *user, int n_tasks, sf_task_fn fn, void *arg);

/* Data-parallel hook: sums n floats element-wise across all replicas, in place, so that every
   replica ends with the same bits (an adapter that adds in rank order, 0 + 1 + 2 ..., makes the
   sum independent of the network, see examples/06_data_parallel_mpi.c). Returns 0 on success.
   Every replica must make the same calls in the same order. */
typedef int (*sf_allreduce_fn)(void *user, float *data, size_t n);

/* Caller-owned context: error reporting, threading and data-parallel hooks, scratch memory.
   `sf_context ctx = {0};` is valid (serial). Use one context per thread; release it at the end. */
typedef struct sf_context {
    sf_result result;                /* code of the last error (SF_OK if none) */
    char message[256];               /* one line describing the last error */
    sf_parallel_for_fn parallel_for; /* NULL: run tasks serially in the calling thread */
    void *parallel_user;             /* first argument of parallel_for */
    void *scratch;                   /* internal work buffer, grown on demand, kept until release */
    size_t scratch_size;
    sf_allreduce_fn allreduce;       /* NULL: one replica (no data-parallel training) */
    void *allreduce_user;            /* first argument of allreduce */
    int replica, n_replicas;         /* this process's rank and the number of replicas (0: 1) */
} sf_context;

SFDEF void sf_context_release(sf_context *ctx);    /* frees the scratch buffer */
SFDEF void sf_clear_error(sf_context *ctx);
/* Records an error (printf-style message) and returns r, so `return sf_error(ctx, ...)` reads well. */
SFDEF sf_result sf_error(sf_context *ctx, sf_result r, const char *fmt, ...)
#if defined(__GNUC__) || defined(__clang__)
    __attribute__((format(printf, 3, 4)))
#endif
    ;
/* Runs fn over n_tasks through the context's hook (serially when there is none). */
SFDEF void sf_parallel_run(sf_context *ctx, int n_tasks, sf_task_fn fn, void *arg);

/* Random numbers: PCG32 (64-bit LCG state, XSH-RR output), as in M. E. O'Neill's reference
   pcg32_srandom_r / pcg32_random_r, so streams are reproducible everywhere. */
typedef struct sf_rng { uint64_t state, inc; } sf_rng;
SFDEF void sf_rng_seed(sf_rng *rng, uint64_t seed, uint64_t stream);
SFDEF uint32_t sf_rng_u32(sf_rng *rng);
SFDEF uint32_t sf_rng_below(sf_rng *rng, uint32_t n); /* uniform in [0, n), unbiased; n > 0 */
SFDEF float sf_rng_uniform(sf_rng *rng);    /* [0, 1), 24 random bits */
SFDEF double sf_rng_uniform_double(sf_rng *rng); /* [0, 1), 53 random bits */
SFDEF float sf_rng_normal(sf_rng *rng);     /* N(0, 1), Box-Muller in double precision */

#ifdef SF_THREADS
/* A small pthread pool. n_threads counts the calling thread, so 2 means one extra worker. */
typedef struct sf_thread_pool sf_thread_pool;
SFDEF sf_thread_pool *sf_thread_pool_create(int n_threads);
SFDEF void sf_thread_pool_destroy(sf_thread_pool *pool);
SFDEF int sf_thread_pool_size(const sf_thread_pool *pool);
SFDEF void sf_thread_pool_parallel_for(void *pool, int n_tasks, sf_task_fn fn, void *arg);
/* Plugs the pool into a context (NULL unplugs it). */
SFDEF void sf_context_set_thread_pool(sf_context *ctx, sf_thread_pool *pool);
#endif

/* Writers never need stdio: they emit bytes through this callback (stb's _to_func style).
   Return 0 on success, non-zero to abort the write (the writer then fails with SF_ERR_IO). */
typedef int (*sf_write_fn)(void *user, const void *data, size_t size);

/* ============================================================================================== */
/* === tensor & autograd ======================================================================== */
/* ============================================================================================== */

#define SF_MAX_DIMS 5

typedef struct sf_tensor {
    float *data;                 /* size floats, contiguous row-major */
    float *grad;                 /* same size, or NULL (allocated on demand during backward) */
    int ndim;                    /* 0 (a scalar) .. SF_MAX_DIMS */
    int shape[SF_MAX_DIMS];
    size_t size;                 /* number of elements (1 for a scalar) */
    int requires_grad;           /* gradients flow into this tensor */
    int owned;                   /* internal: 1 if created by sf_tensor_create (heap) */
    float *grad_spare;           /* internal: the buffer sf_params_clear_grad set aside */
} sf_tensor;

/* Heap tensors (leaves). data is zeroed; grad is allocated (zeroed) when requires_grad. */
SFDEF sf_tensor *sf_tensor_create(sf_context *ctx, int ndim, const int *shape, int requires_grad);
SFDEF void sf_tensor_destroy(sf_tensor *t);
SFDEF void sf_tensor_fill(sf_tensor *t, float value);
SFDEF void sf_tensor_zero_grad(sf_tensor *t);
SFDEF int sf_tensor_same_shape(const sf_tensor *a, const sf_tensor *b);
/* "(2, 3, 4)" into buf; returns buf. */
SFDEF const char *sf_tensor_shape_str(const sf_tensor *t, char *buf, size_t cap);

/* Bump allocator with 64-byte alignment. Reset keeps the memory, so a training loop touches each
   page once: after a reset that had to grow, the blocks are merged into one big block. */
typedef struct sf_arena {
    struct sf__arena_block *blocks; /* current block first */
    size_t used;                    /* bytes handed out since the last reset */
    size_t peak;                    /* largest `used` seen */
} sf_arena;
SFDEF void *sf_arena_alloc(sf_arena *arena, size_t bytes); /* NULL when out of memory */
SFDEF void sf_arena_reset(sf_arena *arena);
SFDEF void sf_arena_release(sf_arena *arena);

/* The tape records ops for reverse-mode autodiff. Tensors made by ops live in its arena until
   sf_tape_reset. An op returns NULL on error (message in the context) and every later op given a
   NULL input returns NULL too, so one check at the end of a forward pass is enough. An op whose
   inputs need no gradient records nothing, and `no_grad` turns recording off altogether. */
typedef struct sf_tape {
    sf_context *ctx;
    sf_arena arena;
    struct sf__node *last;   /* most recent recorded op */
    int n_nodes;
    int no_grad;             /* 1: do not record (inference) */
    sf_result error;         /* first error since the last reset */
} sf_tape;

SFDEF void sf_tape_init(sf_tape *tape, sf_context *ctx);
SFDEF void sf_tape_reset(sf_tape *tape);
SFDEF void sf_tape_release(sf_tape *tape);
/* Back-propagates from a one-element tensor (d loss = 1), accumulating into the .grad of every
   tensor that requires it (leaf gradients accumulate across calls: zero them between steps). */
SFDEF sf_result sf_backward(sf_tape *tape, sf_tensor *loss);
/* Same from any tensor y with a given upstream gradient dy (y->size floats). */
SFDEF sf_result sf_backward_from(sf_tape *tape, sf_tensor *y, const float *dy);

/* Arena tensors: uninitialized, zeroed, or a copy of data. They never require grad. */
SFDEF sf_tensor *sf_tape_tensor(sf_tape *tape, int ndim, const int *shape);
SFDEF sf_tensor *sf_tape_zeros(sf_tape *tape, int ndim, const int *shape);
SFDEF sf_tensor *sf_tape_from(sf_tape *tape, int ndim, const int *shape, const float *data);
/* Arena index arrays (for gather/scatter/segment ops built on the fly). */
SFDEF int32_t *sf_tape_ints(sf_tape *tape, size_t count);

/* Elementwise arithmetic. Shapes: equal, or the smaller operand broadcasts when its shape is a
   trailing part of the larger one's (a scalar, a row vector (C) against (N, C), (H, W) against
   (N, C, H, W), ...). The result has the larger shape. */
SFDEF sf_tensor *sf_add(sf_tape *t, sf_tensor *a, sf_tensor *b);
SFDEF sf_tensor *sf_sub(sf_tape *t, sf_tensor *a, sf_tensor *b);
SFDEF sf_tensor *sf_mul(sf_tape *t, sf_tensor *a, sf_tensor *b);
SFDEF sf_tensor *sf_div(sf_tape *t, sf_tensor *a, sf_tensor *b);
SFDEF sf_tensor *sf_scale(sf_tape *t, sf_tensor *x, float s);

/* C = op(A) op(B) for 2-D tensors; op transposes when the flag is set. (M, K) x (K, N) -> (M, N) */
SFDEF sf_tensor *sf_matmul(sf_tape *t, sf_tensor *a, sf_tensor *b, int trans_a, int trans_b);

/* Reductions. Along an axis the axis is removed: (A, B, C) summed over axis 1 is (A, C). */
SFDEF sf_tensor *sf_sum(sf_tape *t, sf_tensor *x);              /* -> scalar */
SFDEF sf_tensor *sf_mean(sf_tape *t, sf_tensor *x);             /* -> scalar */
SFDEF sf_tensor *sf_sum_axis(sf_tape *t, sf_tensor *x, int axis);
SFDEF sf_tensor *sf_mean_axis(sf_tape *t, sf_tensor *x, int axis);

/* Shape ops. reshape shares the data (one entry of shape may be -1: inferred). slice takes
   [start, start + length) along axis. concat joins n tensors that agree except along axis. */
SFDEF sf_tensor *sf_reshape(sf_tape *t, sf_tensor *x, int ndim, const int *shape);
SFDEF sf_tensor *sf_transpose(sf_tape *t, sf_tensor *x);        /* (M, N) -> (N, M) */
SFDEF sf_tensor *sf_concat(sf_tape *t, sf_tensor **xs, int n, int axis);
SFDEF sf_tensor *sf_slice(sf_tape *t, sf_tensor *x, int axis, int start, int length);

/* Row ops: a "row" is everything after the first dimension, so (N, C) has N rows of C values and
   (N, C, D) N rows of C*D. Index arrays are copied, the caller may free them at once.
   gather:      out[i] = x[idx[i]]                      (N, ...) -> (n_idx, ...)
   scatter_add: out[idx[i]] += x[i], out starts at 0    (n_idx, ...) -> (n_out, ...)
   segment_max / segment_mean: rows grouped by seg[i] in [0, n_seg); an empty segment gives 0.
   segment_max keeps the argmax for backward (ties: the first row). (N, ...) -> (n_seg, ...) */
SFDEF sf_tensor *sf_gather_rows(sf_tape *t, sf_tensor *x, const int32_t *idx, int n_idx);
SFDEF sf_tensor *sf_scatter_add_rows(sf_tape *t, sf_tensor *x, const int32_t *idx, int n_out);
SFDEF sf_tensor *sf_segment_max(sf_tape *t, sf_tensor *x, const int32_t *seg, int n_seg);
SFDEF sf_tensor *sf_segment_mean(sf_tape *t, sf_tensor *x, const int32_t *seg, int n_seg);

/* Matrix multiply on raw row-major buffers, BLAS semantics:
   C = alpha op(A) op(B) + beta C, op(A) (M, K), op(B) (K, N), C (M, N). With beta == 0, C is
   not read (it may hold NaN). Blocked and packed, AVX-512 / AVX2 micro-kernels with a scalar
   path, parallel through the context; every element of C is summed in the same order whatever
   the thread count. Needs scratch memory from the context (SF_ERR_NOMEM if it cannot grow). */
SFDEF sf_result sf_sgemm(sf_context *ctx, int trans_a, int trans_b, int m, int n, int k,
                         float alpha, const float *a, int lda, const float *b, int ldb,
                         float beta, float *c, int ldc);

/* Graph and patch types are defined with the meshes below; the graph layers only take them. */
typedef struct sf_graph sf_graph;
typedef struct sf_patch_hierarchy sf_patch_hierarchy;

/* ============================================================================================== */
/* === layers: linear, activations, softmax, losses ============================================= */
/* ============================================================================================== */

/* y = x W^T + b: x (N, in), W (out, in) as in PyTorch, b (out) or NULL -> (N, out) */
SFDEF sf_tensor *sf_linear(sf_tape *t, sf_tensor *x, sf_tensor *w, sf_tensor *b);

SFDEF sf_tensor *sf_relu(sf_tape *t, sf_tensor *x);
SFDEF sf_tensor *sf_leaky_relu(sf_tape *t, sf_tensor *x, float negative_slope);
SFDEF sf_tensor *sf_elu(sf_tape *t, sf_tensor *x, float alpha);
SFDEF sf_tensor *sf_tanh(sf_tape *t, sf_tensor *x);
SFDEF sf_tensor *sf_sigmoid(sf_tape *t, sf_tensor *x);
SFDEF sf_tensor *sf_exp(sf_tape *t, sf_tensor *x);
SFDEF sf_tensor *sf_log(sf_tape *t, sf_tensor *x);
SFDEF sf_tensor *sf_sqrt(sf_tape *t, sf_tensor *x);
SFDEF sf_tensor *sf_square(sf_tape *t, sf_tensor *x);

/* softmax(x / temperature) along axis (temperature 0 means 1). */
SFDEF sf_tensor *sf_softmax(sf_tape *t, sf_tensor *x, int axis, float temperature);
SFDEF sf_tensor *sf_log_softmax(sf_tape *t, sf_tensor *x, int axis, float temperature);
/* Each row (last axis) divided by max(||row||_2, eps), as torch.nn.functional.normalize;
   eps 0 means 1e-12. */
SFDEF sf_tensor *sf_l2_normalize_rows(sf_tape *t, sf_tensor *x, float eps);

/* Losses, means over all elements -> scalar. */
SFDEF sf_tensor *sf_mse(sf_tape *t, sf_tensor *a, sf_tensor *b);
/* Binary cross-entropy on logits x against targets z in [0, 1], computed stably. */
SFDEF sf_tensor *sf_bce_with_logits(sf_tape *t, sf_tensor *x, sf_tensor *z);

/* ============================================================================================== */
/* === layers: conv3d, pooling, unpooling, batchnorm ============================================ */
/* ============================================================================================== */

#define SF_CONV3D_MAX_KERNEL 15

/* 3-D convolution as PyTorch's conv3d with stride 1 and "same" zero padding (k/2 on each side):
   x (N, Cin, D, H, W), w (Cout, Cin, k, k, k) with k odd, b (Cout) or NULL -> (N, Cout, D, H, W).
   im2col over blocks of output voxels (workspace from the tape's arena) feeding sf_sgemm;
   parallel through the context, the same bits for any thread count. */
SFDEF sf_tensor *sf_conv3d(sf_tape *t, sf_tensor *x, sf_tensor *w, sf_tensor *b);
/* Upconvolution: corner un-pooling (sf_unpool3d) followed by sf_conv3d, fused. Output voxel
   (2d+rd, 2h+rh, 2w+rw) only meets inputs through the taps of matching parity, so each of the
   8 parity classes is a small convolution on the coarse grid (5^3 kernel: 27, 18, 12 or 8 taps,
   about 1/8 of the dense work). x (N, Cin, D, H, W) -> (N, Cout, 2D, 2H, 2W). */
SFDEF sf_tensor *sf_upconv3d(sf_tape *t, sf_tensor *x, sf_tensor *w, sf_tensor *b);
/* 2x2x2 max pooling with stride 2 (odd sizes round down, as PyTorch), argmax kept for backward
   (ties: the first in (d, h, w) order). (N, C, D, H, W) -> (N, C, D/2, H/2, W/2) */
SFDEF sf_tensor *sf_max_pool3d(sf_tape *t, sf_tensor *x);
/* Corner un-pooling: y[.., 2d, 2h, 2w] = x[.., d, h, w], zeros elsewhere.
   (N, C, D, H, W) -> (N, C, 2D, 2H, 2W) */
SFDEF sf_tensor *sf_unpool3d(sf_tape *t, sf_tensor *x);

/* Batch normalization over axis 1 of x (N, C, ...): (N, C) as BatchNorm1d, (N, C, D, H, W) as
   BatchNorm3d. gamma, beta (C) or NULL (no affine part). Training: normalize with the batch's
   mean and biased variance and, when the running tensors are given, update them as PyTorch does
   (r = (1 - momentum) r + momentum * batch value, the variance unbiased). Inference: normalize
   with the running statistics. Zero options mean PyTorch's defaults. */
typedef struct sf_batchnorm_options {
    int training;     /* 1: batch statistics (and update the running ones); 0: running ones */
    float momentum;   /* default 0.1 */
    float eps;        /* default 1e-5 */
    int leaky_relu;   /* 1: y = leaky_relu(normalized, negative_slope) in the same pass (saves a
                         tensor and two passes over it each way); 0: no activation */
    float negative_slope; /* of that leaky ReLU; 0 gives a plain ReLU */
} sf_batchnorm_options;
SFDEF sf_tensor *sf_batchnorm(sf_tape *t, sf_tensor *x, sf_tensor *gamma, sf_tensor *beta,
                              sf_tensor *running_mean, sf_tensor *running_var,
                              const sf_batchnorm_options *opts);

/* ============================================================================================== */
/* === layers: FeaStConv, patch pooling ========================================================= */
/* ============================================================================================== */

/* FeaStConv (Verma et al. 2018) as PyTorch Geometric's FeaStConv(in, out, heads=M, t_inv=True):
       q_ij = softmax_m(u_m . (x_j - x_i) + c_m)
       y_i  = b + 1/|N(i) + {i}| * sum_{j in N(i) + {i}} sum_m q_ij,m W_m x_j
   over the CSR graph g (row i lists the nodes j sending to i; self-loops in g are ignored and
   one is added, as PyG does). Parameters in PyG's layout: w (M*out, in) = lin.weight, u (M, in)
   = u.weight, c (M), b (out) or NULL. x (N, in) -> (N, out). Fused: per node the attention-
   weighted means of the neighbors' x (M, in) are formed first, then a matrix multiply applies
   W to 1024 nodes at a time; no per-edge tensor of M x out values exists, and the edges only
   read rows of x. Parallel over nodes through the context, deterministic for any thread count. The
   graph must outlive the tape's backward pass. */
SFDEF sf_tensor *sf_feastconv(sf_tape *t, sf_tensor *x, const sf_graph *g, sf_tensor *w, sf_tensor *u,
                              sf_tensor *c, sf_tensor *b);

/* out[d] = max over the pairs k with dst[k] == d of x[src[k]] (channel-wise, argmax kept for
   backward; a destination without pairs gets 0). (n_src, C) -> (n_out, C). Patch pooling
   l-1 -> l is sf_pair_max(x, overlap_fine, overlap_coarse), unpooling l -> l-1 is
   sf_pair_max(x, overlap_coarse, overlap_fine); index arrays are copied. */
SFDEF sf_tensor *sf_pair_max(sf_tape *t, sf_tensor *x, const int32_t *src, const int32_t *dst, int n_pairs, int n_out);
/* Pooling between the levels of a patch hierarchy (max over overlapping patches, see above). */
SFDEF sf_tensor *sf_patch_pool(sf_tape *t, sf_tensor *x, const sf_patch_hierarchy *h, int coarse_level);
SFDEF sf_tensor *sf_patch_unpool(sf_tape *t, sf_tensor *x, const sf_patch_hierarchy *h, int coarse_level);
/* Vertices -> level l: max over each patch's vertices; level l -> vertices: each vertex takes
   its patch's row. */
SFDEF sf_tensor *sf_pool_vertices(sf_tape *t, sf_tensor *x, const sf_patch_hierarchy *h, int level);
SFDEF sf_tensor *sf_unpool_vertices(sf_tape *t, sf_tensor *x, const sf_patch_hierarchy *h, int level);

/* ============================================================================================== */
/* === optimizers & checkpoints ================================================================= */
/* ============================================================================================== */

/* A named set of persistent tensors (parameters, or anything to checkpoint). Zero-initialize. */
typedef struct sf_params {
    int count, cap;
    char **names;
    sf_tensor **tensors;
} sf_params;
/* Creates a zeroed parameter with a gradient buffer; names must be unique. */
SFDEF sf_tensor *sf_params_add(sf_context *ctx, sf_params *ps, const char *name, int ndim,
                               const int *shape);
SFDEF sf_tensor *sf_params_find(const sf_params *ps, const char *name);
SFDEF void sf_params_zero_grad(sf_params *ps);
/* As PyTorch's zero_grad(set_to_none=True): every grad becomes NULL (no gradient yet) and its
   buffer is set aside; the next backward takes it back, and an op that writes all of it (the
   weight gradient of sf_linear) overwrites it instead of adding to zeros. Saves zeroing the
   buffers and one read of the largest. The optimizers skip parameters whose grad is NULL. */
SFDEF void sf_params_clear_grad(sf_params *ps);
SFDEF size_t sf_params_num_values(const sf_params *ps);
SFDEF void sf_params_free(sf_params *ps);

/* Initializers. Fans follow PyTorch: for a shape (out, in, k...) fan_in = in*prod(k),
   fan_out = out*prod(k); a 1-D tensor has fan_in = fan_out = its size. */
SFDEF void sf_tensor_fans(const sf_tensor *t, int *fan_in, int *fan_out);
SFDEF void sf_init_constant(sf_tensor *t, float value);
SFDEF void sf_init_uniform(sf_tensor *t, sf_rng *rng, float lo, float hi);
SFDEF void sf_init_normal(sf_tensor *t, sf_rng *rng, float mean, float stddev);
SFDEF void sf_init_xavier_uniform(sf_tensor *t, sf_rng *rng); /* U(+-sqrt(6/(fan_in+fan_out))) */
SFDEF void sf_init_xavier_normal(sf_tensor *t, sf_rng *rng);  /* N(0, 2/(fan_in+fan_out)) */
SFDEF void sf_init_he_uniform(sf_tensor *t, sf_rng *rng);     /* U(+-sqrt(6/fan_in)) */
SFDEF void sf_init_he_normal(sf_tensor *t, sf_rng *rng);      /* N(0, 2/fan_in) */

/* Options: a field left at 0 takes its default; a negative value means an explicit 0 (so
   beta1 = -1 gives beta1 = 0). */
typedef struct sf_adam_options {
    float lr;            /* default 1e-3 */
    float beta1;         /* default 0.9 */
    float beta2;         /* default 0.999 */
    float eps;           /* default 1e-8 */
    float weight_decay;  /* default 0 */
    int decoupled;       /* 1: AdamW (p -= lr*wd*p), 0: L2 added to the gradient (torch.optim.Adam) */
} sf_adam_options;
typedef struct sf_sgd_options {
    float lr;            /* default 1e-2 */
    float momentum;      /* default 0 */
    float weight_decay;  /* default 0, L2 added to the gradient */
    int nesterov;
} sf_sgd_options;

typedef enum sf_optimizer_kind { SF_OPTIM_ADAM = 1, SF_OPTIM_SGD = 2 } sf_optimizer_kind;

/* Update rules as torch.optim.Adam / AdamW / SGD (dampening 0). State tensors are kept per
   parameter (Adam: m, v; SGD: momentum buffer) and checkpointed with the parameters. */
typedef struct sf_optimizer {
    sf_optimizer_kind kind;
    float lr, beta1, beta2, eps, weight_decay, momentum;
    int decoupled, nesterov;
    int64_t step;          /* steps taken */
    double grad_sq;        /* the sum of the squared gradients the last step used (the global norm
                              squared, summed in passing in an order fixed by the task split; NaN
                              or infinite when a gradient was) */
    sf_params *params;
    sf_params state;       /* "adam.m.NAME", "adam.v.NAME" or "sgd.momentum.NAME" */
    sf_context *ctx;       /* the context given at init: its parallel_for splits the update */
} sf_optimizer;

#ifndef SF_NO_TRAINING
SFDEF sf_result sf_optimizer_init_adam(sf_context *ctx, sf_optimizer *opt, sf_params *ps,
                                       const sf_adam_options *options);
SFDEF sf_result sf_optimizer_init_sgd(sf_context *ctx, sf_optimizer *opt, sf_params *ps,
                                      const sf_sgd_options *options);
SFDEF void sf_optimizer_step(sf_optimizer *opt);   /* uses opt->lr, which a schedule may set */
SFDEF void sf_optimizer_release(sf_optimizer *opt);
/* Scales all gradients so their global L2 norm is at most max_norm (as
   torch.nn.utils.clip_grad_norm_, factor max_norm / (norm + 1e-6)); returns the norm before. */
SFDEF float sf_clip_grad_norm(sf_params *ps, float max_norm);
#endif

/* Piecewise-constant learning rate by epoch: pieces sorted by start epoch; the rate of an epoch
   is that of the last piece starting at or before it (the first piece before it starts). */
#define SF_MAX_LR_PIECES 16
typedef struct sf_lr_schedule {
    int n;
    int start_epoch[SF_MAX_LR_PIECES];
    float lr[SF_MAX_LR_PIECES];
} sf_lr_schedule;
SFDEF sf_result sf_lr_schedule_add(sf_context *ctx, sf_lr_schedule *s, int start_epoch, float lr);
SFDEF float sf_lr_schedule_at(const sf_lr_schedule *s, int epoch);

/* --- safetensors ------------------------------------------------------------------------------
   File: 8-byte little-endian header length N, N bytes of JSON
   {"NAME": {"dtype": "F32", "shape": [2, 3], "data_offsets": [begin, end]}, ...,
    "__metadata__": {"key": "value", ...}}, then the data buffer; offsets are relative to the
   buffer, little-endian, row-major. The reader is strict: header at most 100 MB and inside the
   file, every tensor's bytes equal to its shape x dtype size, inside the buffer, no overlaps and
   no holes, unique names, at most 8 dimensions, sizes that cannot overflow. */
typedef enum sf_dtype {
    SF_DTYPE_F32 = 0, SF_DTYPE_F64, SF_DTYPE_F16, SF_DTYPE_BF16,
    SF_DTYPE_I64, SF_DTYPE_I32, SF_DTYPE_I16, SF_DTYPE_I8, SF_DTYPE_U8, SF_DTYPE_BOOL,
    SF_DTYPE_U16, SF_DTYPE_U32, SF_DTYPE_U64, SF_DTYPE_COUNT
} sf_dtype;
SFDEF const char *sf_dtype_name(sf_dtype d);   /* "F32", ... as in the safetensors header */
SFDEF size_t sf_dtype_size(sf_dtype d);

#define SF_ST_MAX_DIMS 8
typedef struct sf_st_tensor {
    const char *name;
    sf_dtype dtype;
    int ndim;
    int64_t shape[SF_ST_MAX_DIMS];
    uint64_t numel;
    const unsigned char *data;   /* points into the file buffer */
    size_t nbytes;
} sf_st_tensor;

typedef struct sf_safetensors {
    int n_tensors;
    sf_st_tensor *tensors;       /* in header order */
    int n_meta;
    const char **meta_keys, **meta_values;
    /* internal */
    char *strings;               /* decoded names and metadata */
    unsigned char *owned;        /* the file buffer when loaded from a file */
} sf_safetensors;

/* Parses a safetensors image in memory; the result points into buf (keep it alive). */
SFDEF sf_result sf_safetensors_parse(sf_context *ctx, const void *buf, size_t size,
                                     sf_safetensors *out);
SFDEF void sf_safetensors_free(sf_safetensors *st);
SFDEF const sf_st_tensor *sf_safetensors_find(const sf_safetensors *st, const char *name);
SFDEF const char *sf_safetensors_meta(const sf_safetensors *st, const char *key);
/* Converts any floating or integer dtype into float32 (count must equal numel). */
SFDEF sf_result sf_safetensors_read_f32(sf_context *ctx, const sf_st_tensor *t, float *dst,
                                        size_t count);

/* One float32 tensor to write. */
typedef struct sf_st_write_item {
    const char *name;
    const float *data;
    int ndim;
    const int *shape;
} sf_st_write_item;
/* One tensor of any dtype to write, its elements in host byte order (swapped to little-endian
   on a big-endian host). */
typedef struct sf_st_write_typed {
    const char *name;
    sf_dtype dtype;
    const void *data;
    int ndim;
    const int *shape;
} sf_st_write_typed;
/* meta: n_meta key/value pairs laid out as {key0, value0, key1, value1, ...}. */
SFDEF sf_result sf_safetensors_write_to_func(sf_context *ctx, sf_write_fn fn, void *user,
                                             const sf_st_write_item *items, int n_items,
                                             const char *const *meta, int n_meta);
SFDEF sf_result sf_safetensors_write_typed_to_func(sf_context *ctx, sf_write_fn fn, void *user,
                                                   const sf_st_write_typed *items, int n_items,
                                                   const char *const *meta, int n_meta);

/* Checkpoints: the params by name, the optimizer state (if opt) and metadata strings, with
   "shapeflow.version", "optim.kind", "optim.step" and the optimizer's hyper-parameters. Loading
   requires every parameter with the same shape (float dtypes are converted), so a model trained
   elsewhere loads if its names match. */
SFDEF sf_result sf_checkpoint_save_to_func(sf_context *ctx, sf_write_fn fn, void *user,
                                           const sf_params *ps, const sf_optimizer *opt,
                                           const char *const *meta, int n_meta);
SFDEF sf_result sf_checkpoint_load_memory(sf_context *ctx, const void *buf, size_t size,
                                          sf_params *ps, sf_optimizer *opt);

#ifndef SF_NO_STDIO
SFDEF sf_result sf_safetensors_load_file(sf_context *ctx, const char *path, sf_safetensors *out);
/* Written to a temporary file next to path, then renamed over it: a reader never sees a half
   file and a failed write leaves the old file intact. */
SFDEF sf_result sf_safetensors_write_file(sf_context *ctx, const char *path,
                                          const sf_st_write_item *items, int n_items,
                                          const char *const *meta, int n_meta);
SFDEF sf_result sf_checkpoint_save(sf_context *ctx, const char *path, const sf_params *ps,
                                   const sf_optimizer *opt, const char *const *meta, int n_meta);
SFDEF sf_result sf_checkpoint_load(sf_context *ctx, const char *path, sf_params *ps,
                                   sf_optimizer *opt);
/* Reads a whole file into memory (SF_FREE it); the building block of every file loader. */
SFDEF sf_result sf_read_file(sf_context *ctx, const char *path, unsigned char **data, size_t *size);
/* Atomic write: produce(fn, user) writes through the callback into a temp file that is renamed
   over path only if everything succeeded. */
typedef sf_result (*sf_produce_fn)(sf_context *ctx, sf_write_fn fn, void *fn_user, void *user);
SFDEF sf_result sf_write_file_atomic(sf_context *ctx, const char *path, sf_produce_fn produce,
                                     void *user);
#endif

/* --- gradient checking ------------------------------------------------------------------------
   Compares the tape's gradients with central differences. fn builds an output from the inputs
   (which must require grad); the checker reduces it to L = sum(r * y) with a fixed random r,
   evaluated in double precision from the float outputs, so the only error is the op's own float
   rounding. An element passes when |analytic - numeric| <= atol + rtol * max(|a|, |n|). */
#ifndef SF_NO_TRAINING
typedef sf_tensor *(*sf_gradcheck_fn)(sf_tape *t, sf_tensor **inputs, void *user);
typedef struct sf_gradcheck_options {
    double step;          /* default 1e-3 */
    double atol;          /* default 1e-3 */
    double rtol;          /* default 1e-2 */
    int max_per_input;    /* elements checked per input, sampled when larger; default 64 */
    uint64_t seed;        /* for r and the sample */
} sf_gradcheck_options;
typedef struct sf_gradcheck_report {
    int checked, failed;
    double max_abs_err;
    int worst_input;      /* where the largest error was */
    size_t worst_index;
    double worst_analytic, worst_numeric;
} sf_gradcheck_report;
SFDEF sf_result sf_gradcheck(sf_context *ctx, sf_gradcheck_fn fn, void *user, sf_tensor **inputs,
                             int n_inputs, const sf_gradcheck_options *options,
                             sf_gradcheck_report *report);
#endif

/* ============================================================================================== */
/* === mesh: types, I/O, normals, adjacency, sampling =========================================== */
/* ============================================================================================== */

/* A triangle mesh (or, with n_faces = 0, a point set). Arrays are SF_MALLOC'ed; sf_mesh_free. */
typedef struct sf_mesh {
    int n_vertices, n_faces;
    float *positions;          /* (V, 3) */
    int32_t *faces;            /* (F, 3) vertex indices, counter-clockwise seen from outside */
    float *normals;            /* (V, 3) or NULL */
    unsigned char *colors;     /* (V, 4) RGBA or NULL */
} sf_mesh;

/* XYZ: a point set, one "x y z [nx ny nz]" per line. */
typedef enum sf_mesh_format { SF_MESH_AUTO = 0, SF_MESH_OBJ, SF_MESH_OFF, SF_MESH_PLY, SF_MESH_XYZ } sf_mesh_format;

/* Hard limit on element counts, whatever a header says (counts are also bounded by file size). */
#define SF_MESH_MAX_ELEMENTS (1 << 28)

typedef struct sf_mesh_load_options {
    sf_mesh_format format;     /* SF_MESH_AUTO: from the file name's extension, else the contents */
    int drop_invalid_faces;    /* 1: skip faces with out-of-range indices (counted in the report)
                                  instead of failing */
} sf_mesh_load_options;

typedef struct sf_mesh_load_report {
    int polygons_triangulated; /* faces with more than 3 corners, split as fans */
    int faces_dropped;         /* invalid faces skipped (drop_invalid_faces) */
} sf_mesh_load_report;

typedef struct sf_mesh_save_options {
    sf_mesh_format format;     /* SF_MESH_AUTO: from the file name's extension */
    int ascii;                 /* PLY: ASCII instead of binary little-endian */
    int big_endian;            /* PLY: binary big-endian */
} sf_mesh_save_options;

/* Allocates V vertices and F faces (zeroed), with normals/colors when asked. */
SFDEF sf_result sf_mesh_alloc(sf_context *ctx, sf_mesh *m, int n_vertices, int n_faces, int with_normals, int with_colors);
SFDEF void sf_mesh_free(sf_mesh *m);
/* A deep copy into a zeroed dst (positions, faces, and normals and colors when src has them). */
SFDEF sf_result sf_mesh_copy(sf_context *ctx, const sf_mesh *src, sf_mesh *dst);
/* Reads OBJ / OFF (OFF, COFF, NOFF, CNOFF, STOFF) / PLY (ascii, binary little/big endian) /
   XYZ from memory; `name` is used in error messages (file name, line or byte offset, what is
   wrong). NaN or infinite coordinates, out-of-range indices, absurd counts, truncated data and
   files without any vertex are errors; polygons become triangle fans. */
SFDEF sf_result sf_mesh_load_memory(sf_context *ctx, const void *data, size_t size, const char *name,
                                    const sf_mesh_load_options *opts, sf_mesh *out, sf_mesh_load_report *report);
SFDEF sf_result sf_mesh_save_to_func(sf_context *ctx, const sf_mesh *m, const sf_mesh_save_options *opts,
                                     sf_write_fn fn, void *user);
#ifndef SF_NO_STDIO
SFDEF sf_result sf_mesh_load(sf_context *ctx, const char *path, const sf_mesh_load_options *opts, sf_mesh *out,
                             sf_mesh_load_report *report);
SFDEF sf_result sf_mesh_save(sf_context *ctx, const char *path, const sf_mesh *m, const sf_mesh_save_options *opts);
#endif
SFDEF sf_mesh_format sf_mesh_format_from_name(const char *name);

/* Cleaning: drops faces with out-of-range indices, degenerate faces (a repeated vertex, or zero
   area) and then vertices no face uses (renumbering the rest; a mesh without faces keeps its
   vertices). vertex_map (V entries, may be NULL) receives each old vertex's new index or -1.
   With dry_run the mesh is left alone and only the report is filled. */
typedef struct sf_mesh_clean_report {
    int faces_out_of_range, faces_repeated_vertex, faces_zero_area, vertices_unreferenced;
} sf_mesh_clean_report;
SFDEF sf_result sf_mesh_clean(sf_context *ctx, sf_mesh *m, int dry_run, int32_t *vertex_map, sf_mesh_clean_report *report);
/* Checks indices in range and coordinates finite (for meshes built in code). */
SFDEF sf_result sf_mesh_validate(sf_context *ctx, const sf_mesh *m);

/* Area-weighted vertex normals (unit length; an isolated vertex gets 0); allocates m->normals. */
SFDEF sf_result sf_mesh_compute_normals(sf_context *ctx, sf_mesh *m);
SFDEF void sf_mesh_bounds(const sf_mesh *m, float lo[3], float hi[3]);
SFDEF double sf_mesh_area(const sf_mesh *m);
/* Moves the area-weighted surface centroid to the origin and scales to unit area; returns the
   applied center and scale (p' = (p - center) * scale). Needs a positive area. */
SFDEF sf_result sf_mesh_normalize(sf_context *ctx, sf_mesh *m, float center[3], float *scale);

/* Unique undirected edges (u < v, sorted) with the number of faces using each. */
typedef struct sf_mesh_edges {
    int n_edges;
    int32_t *vertices;         /* (E, 2) */
    int32_t *face_count;       /* (E) 1 = boundary, 2 = manifold interior, > 2 = non-manifold */
} sf_mesh_edges;
SFDEF sf_result sf_mesh_edges_build(sf_context *ctx, const sf_mesh *m, sf_mesh_edges *out);
SFDEF void sf_mesh_edges_free(sf_mesh_edges *e);

/* A graph in CSR form: the neighbors of v are adj[offsets[v] .. offsets[v+1]), sorted, with edge
   lengths in weights (NULL for unweighted graphs such as patch graphs). */
struct sf_graph {
    int n_nodes;
    int32_t *offsets;          /* (n + 1) */
    int32_t *adj;              /* (offsets[n]) */
    double *weights;           /* (offsets[n]) or NULL */
};
/* The mesh edge graph with Euclidean edge lengths. */
SFDEF sf_result sf_mesh_graph(sf_context *ctx, const sf_mesh *m, sf_graph *out);
SFDEF void sf_graph_free(sf_graph *g);
/* Connected components: comp[v] in [0, n), numbered in order of their smallest vertex. */
SFDEF sf_result sf_graph_components(sf_context *ctx, const sf_graph *g, int32_t *comp, int *n_components);
SFDEF double sf_mesh_mean_edge_length(sf_context *ctx, const sf_mesh *m);

/* Area-weighted uniform surface samples: the triangle, barycentric coordinates (weights of its
   corners 0, 1, 2) and the point. Deterministic for a given rng state. */
typedef struct sf_surface_sample { int32_t face; float bary[3]; float point[3]; } sf_surface_sample;
SFDEF sf_result sf_mesh_sample_surface(sf_context *ctx, const sf_mesh *m, int n, sf_rng *rng, sf_surface_sample *out);
/* 1-to-4 midpoint subdivision: every edge gets its midpoint (shared by its faces), every face
   four faces of the same orientation; colors are averaged, normals recomputed. The shape does
   not change, only its sampling (a finer mesh follows a deformation more closely). */
SFDEF sf_result sf_mesh_subdivide(sf_context *ctx, sf_mesh *m);

/* ============================================================================================== */
/* === geodesics & patches ====================================================================== */
/* ============================================================================================== */

/* Dijkstra (binary heap) from one or many sources over a weighted graph. dist (n) gets the
   distance to the nearest source (INFINITY where unreachable); nearest (n, may be NULL) gets the
   index into `sources` of that source, ties going to the earlier source, -1 where unreachable. */
SFDEF sf_result sf_dijkstra(sf_context *ctx, const sf_graph *g, const int32_t *sources, int n_sources,
                            double *dist, int32_t *nearest);

/* Farthest point sampling: centers[0] = start, then each next center is the vertex farthest from
   all previous ones (largest distance, smallest index among equals; an unreachable vertex has
   infinite distance and is taken first, so every connected component gets a center). Each new
   center's front is propagated only where it improves the distance map. dist (n, may be NULL)
   receives the final distance map, nearest (n, may be NULL) the index of each vertex's nearest
   center (its Voronoi cell, ties to the earlier center). */
SFDEF sf_result sf_farthest_point_sampling(sf_context *ctx, const sf_graph *g, int n_centers, int start,
                                           int32_t *centers, double *dist, int32_t *nearest);

#define SF_MAX_PATCH_LEVELS 8

typedef struct sf_patch_options {
    int n_levels;                        /* coarse levels; 0: 3 */
    int counts[SF_MAX_PATCH_LEVELS];     /* patches per level, non-increasing; 0: 800, 200, 50 */
    int use_start_vertex;                /* 1: start FPS at start_vertex, 0: seeded random vertex */
    int start_vertex;
    uint64_t seed;
    int skip_center_distances;           /* 1: leave the center distance matrices out */
} sf_patch_options;

/* Level 0 is the vertices themselves; level l >= 1 has the first n FPS centers and their Voronoi
   cells. overlap pairs are the unique (level l-1 patch, level l patch) pairs sharing a vertex,
   sorted by coarse patch then fine patch: pooling l-1 -> l is a segment max over them grouped by
   coarse patch, unpooling a segment max grouped by fine patch. */
typedef struct sf_patch_level {
    int n_patches;
    int requested;                       /* the count asked for (before clamping) */
    int32_t *centers;                    /* (n) center vertex of each patch, FPS order */
    int32_t *patch_of_vertex;            /* (V) */
    sf_graph graph;                      /* patch adjacency (unweighted): a mesh edge joins them */
    int n_overlap;
    int32_t *overlap_fine, *overlap_coarse;   /* (n_overlap) each; level 0 has none */
    double *center_dist;                 /* (n, n) geodesic distances between centers; NULL at level 0 */
} sf_patch_level;

struct sf_patch_hierarchy {
    int n_vertices;
    int n_levels;                        /* levels including level 0 */
    sf_patch_level levels[SF_MAX_PATCH_LEVELS + 1];
    int n_components;
    int clamped;                         /* 1 if some level got another count than requested */
};

SFDEF sf_result sf_patch_hierarchy_build(sf_context *ctx, const sf_graph *g, const sf_patch_options *opts,
                                         sf_patch_hierarchy *out);
/* Fills center_dist of every level >= 1 (done by build unless skip_center_distances). Parallel
   through the context; the matrices are exactly symmetric. */
SFDEF sf_result sf_patch_hierarchy_center_distances(sf_context *ctx, const sf_graph *g, sf_patch_hierarchy *h);
SFDEF void sf_patch_hierarchy_free(sf_patch_hierarchy *h);

/* ============================================================================================== */
/* === voxels, FFD, flow fitting, ray casting, marching cubes =================================== */
/* ============================================================================================== */

/* One convention for the whole section (SPEC.md "Deformation flows"): an axis-aligned cube
   [lo, hi] is cut into R voxels per axis of side h = (hi - lo) / R. Voxel (a, b, c) spans
   lo + [a, a + 1] h on x (b on y, c on z), and its center lo + (a + 1/2) h is FFD lattice vertex
   (a, b, c). Every array over the grid is (R, R, R) with x slowest and z fastest:
   index (a * R + b) * R + c. A network sees the same array as (N, 1, D, H, W) with D = x,
   H = y, W = z. */
#define SF_VOXEL_MAX_RES 512
#define SF_CUBE_DEFAULT_MARGIN 0.05f

typedef struct sf_cube { float lo[3], hi[3]; } sf_cube;

/* The shape cube: centered at the bounding-box center of the points, side = largest extent x
   (1 + 2 margin). margin 0 takes the default 0.05; a negative margin means none. Points that are
   not finite, or all equal (zero extent), are an error. */
SFDEF sf_result sf_shape_cube(sf_context *ctx, const float *points, int n, float margin, sf_cube *out);

typedef struct sf_voxel_grid {
    int res;                     /* R */
    sf_cube cube;
    unsigned char *occ;          /* (R, R, R): 1 occupied, 0 empty */
} sf_voxel_grid;

typedef struct sf_voxelize_options {
    int res;                     /* R in [1, SF_VOXEL_MAX_RES]; 0: 32 */
    float margin;                /* of the shape cube: 0 = 0.05, negative = none */
    int fill;                    /* 1: solid, also the voxels enclosed by the surface */
    int use_cube;                /* 1: voxelize into `cube` instead of the shape's own cube */
    sf_cube cube;
} sf_voxelize_options;

/* Mesh surface: every voxel (a closed box) that a triangle touches, by the separating-axis test
   (Akenine-Moller's 13 axes, in double precision). A mesh without faces is voxelized as its
   points. With fill, then sf_voxel_fill. */
SFDEF sf_result sf_voxelize_mesh(sf_context *ctx, const sf_mesh *m, const sf_voxelize_options *opts,
                                 sf_voxel_grid *out);
/* Points (n, 3): the voxel holding each point; a point on an upper face of the cube goes to the
   last voxel. Points outside the cube (only possible with use_cube) are skipped and counted in
   *n_outside (may be NULL). */
SFDEF sf_result sf_voxelize_points(sf_context *ctx, const float *points, int n, const sf_voxelize_options *opts,
                                   sf_voxel_grid *out, int *n_outside);
/* Solid fill in place: sets every empty voxel that cannot be reached from the grid's border
   through empty voxels (6-connected). */
SFDEF sf_result sf_voxel_fill(sf_context *ctx, sf_voxel_grid *g);
SFDEF sf_result sf_voxel_grid_alloc(sf_context *ctx, sf_voxel_grid *g, int res, const sf_cube *cube); /* empty */
SFDEF void sf_voxel_grid_free(sf_voxel_grid *g);
SFDEF size_t sf_voxel_count(const sf_voxel_grid *g);
SFDEF void sf_voxel_grid_to_floats(const sf_voxel_grid *g, float *dst);   /* (R, R, R) 0.0 / 1.0 */

/* binvox (Kazhdan / Min; ShapeNet's voxelizations): an ASCII header "#binvox 1", "dim d d d",
   optional "translate tx ty tz" and "scale s", "data", then (value, count) byte pairs with y
   fastest, then z, then x. The cube is [translate, translate + scale] (unit cube when absent).
   Version 2 files (values up to 255) load as occupied where the value is not 0. Only cubic grids
   up to SF_VOXEL_MAX_RES are accepted. */
SFDEF sf_result sf_binvox_load_memory(sf_context *ctx, const void *data, size_t size, const char *name,
                                      sf_voxel_grid *out);
SFDEF sf_result sf_binvox_save_to_func(sf_context *ctx, const sf_voxel_grid *g, sf_write_fn fn, void *user);
#ifndef SF_NO_STDIO
SFDEF sf_result sf_binvox_load(sf_context *ctx, const char *path, sf_voxel_grid *out);
SFDEF sf_result sf_binvox_save(sf_context *ctx, const char *path, const sf_voxel_grid *g);   /* atomic */
#endif

/* --- free-form deformation --------------------------------------------------------------------
   For a point p, per axis s = (p - lo) / h - 1/2, a0 = floor(s), u = s - a0; lattice vertices
   a0 - 1 .. a0 + 2 get the weights w(u) of the basis, and p' = p + sum_ijk wx_i wy_j wz_k v[...]
   over the 4 x 4 x 4 stencil; vertices outside [0, R - 1] (ghosts) contribute zero. Both bases
   sum to 1 and reproduce linear fields, so zero flow is the identity.
     SF_FFD_BSPLINE    uniform cubic B-spline ((1-u)^3, 3u^3 - 6u^2 + 4, -3u^3 + 3u^2 + 3u + 1,
                       u^3) / 6: C2 across the lattice planes. The default.
     SF_FFD_BERNSTEIN  the paper's Eq. 1: cubic Bernstein B_i(t) = C(3,i) t^i (1-t)^(3-i) at
                       t = (1 + u) / 3. Jumps where s crosses an integer (the stencil moves and
                       the weights switch from (1,6,12,8)/27 to (8,12,6,1)/27). */
typedef enum sf_ffd_basis { SF_FFD_BSPLINE = 0, SF_FFD_BERNSTEIN = 1 } sf_ffd_basis;
SFDEF const char *sf_ffd_basis_name(sf_ffd_basis b);      /* "bspline", "bernstein" */
SFDEF int sf_ffd_basis_from_name(const char *name);       /* -1 if unknown */
SFDEF void sf_ffd_basis_weights(sf_ffd_basis b, float u, float w[4]);

/* A deformation flow: one displacement per lattice vertex. */
typedef struct sf_flow_field {
    int res;                     /* R */
    sf_cube cube;
    sf_ffd_basis basis;
    float *v;                    /* (R, R, R, 3) */
} sf_flow_field;

SFDEF sf_result sf_flow_field_alloc(sf_context *ctx, sf_flow_field *f, int res, const sf_cube *cube,
                                    sf_ffd_basis basis);   /* zero flow */
SFDEF void sf_flow_field_free(sf_flow_field *f);
/* Network layout (3, R, R, R) <-> the field's (R, R, R, 3). */
SFDEF void sf_flow_field_from_channels(sf_flow_field *f, const float *chw);
SFDEF void sf_flow_field_to_channels(const sf_flow_field *f, float *chw);
/* The 64 (lattice index, weight) pairs of p, x slowest; a ghost vertex gets index -1 (its weight
   is still reported). Returns how many indices are in range. v is not used. */
SFDEF int sf_ffd_weights(const sf_flow_field *f, const float p[3], int32_t idx[64], float w[64]);
/* out (n, 3) = FFD(points); out may be points. Parallel through the context. */
SFDEF sf_result sf_ffd_apply(sf_context *ctx, const sf_flow_field *f, const float *points, int n, float *out);
SFDEF sf_result sf_ffd_apply_mesh(sf_context *ctx, const sf_flow_field *f, sf_mesh *m); /* normals recomputed */

/* Flow fitting (the paper's Eq. 2): the lattice displacements v minimizing
       sum_i |p_i + F(v)(p_i) - p'_i|^2 + lambda |v|^2
   over the vertices that some point touches (a non-zero weight); every other vertex gets exactly
   zero. Solved by conjugate gradients on the normal equations (W'W + lambda I) v = W'(p' - p)
   with a Jacobi preconditioner, in double precision, starting from the weighted average of the
   displacements around each vertex. lambda = damping x the mean diagonal of W'W, so it does not
   depend on the number of points: it keeps vertices that only a few points touch at their edge
   from taking huge values, at a relative bias of about `damping` elsewhere. At the default
   tolerance the points' residual came within 20% of a fully converged solve's (a smooth flow
   on a real mesh, 20k points at 32^3: 25 iterations instead of 900); pass a smaller tolerance
   to go further. */
typedef struct sf_ffd_fit_options {
    double damping;              /* 0: 1e-4; negative: none */
    double smoothness;           /* 0: none (the paper's Eq. 2); > 0: adds smoothness x mean diag x
                                    sum over pairs of touched 6-neighbor vertices of |v_i - v_j|^2 */
    int max_iterations;          /* 0: 2000 */
    double tolerance;            /* on |residual| / |right-hand side| of the normal equations; 0: 1e-4 */
} sf_ffd_fit_options;
typedef struct sf_ffd_fit_report {
    int iterations, converged;
    int n_active;                /* lattice vertices touched by some point */
    double rms_residual, max_residual;   /* |p + F(v)(p) - p'| over the points */
    double rms_target;           /* |p' - p| over the points, for scale */
} sf_ffd_fit_report;
/* f->res, cube and basis say which lattice; f->v receives the flow. src, dst (n, 3). */
SFDEF sf_result sf_ffd_fit(sf_context *ctx, sf_flow_field *f, const float *src, const float *dst, int n,
                           const sf_ffd_fit_options *opts, sf_ffd_fit_report *report);

/* Flow files: safetensors with the float tensor "flow" (R, R, R, 3) and the metadata strings
   "lo" and "hi" ("x,y,z", the cube's corners) and "basis" ("bspline" or "bernstein"; bspline when
   absent). Any float dtype loads (converted to float32). */
SFDEF sf_result sf_flow_field_load_memory(sf_context *ctx, const void *data, size_t size, const char *name,
                                          sf_flow_field *out);
SFDEF sf_result sf_flow_field_save_to_func(sf_context *ctx, const sf_flow_field *f, sf_write_fn fn, void *user);
#ifndef SF_NO_STDIO
SFDEF sf_result sf_flow_field_load(sf_context *ctx, const char *path, sf_flow_field *out);
SFDEF sf_result sf_flow_field_save(sf_context *ctx, const char *path, const sf_flow_field *f);   /* atomic */
#endif

/* A classic global lattice (Sederberg & Parry 1986) for authoring deformations: control points
   P_ijk = origin + i/l S + j/m T + k/n U; a point with local coordinates (s, t, u) in [0, 1]^3
   moves to sum B^l_i(s) B^m_j(t) B^n_k(u) P_ijk (Bernstein polynomials of degrees l, m, n);
   points outside the parallelepiped stay where they are. */
#define SF_SP_MAX_DEGREE 15
typedef struct sf_sp_lattice {
    int l, m, n;                 /* degrees along S, T, U, each in [1, SF_SP_MAX_DEGREE] */
    float origin[3], axes[3][3]; /* X0 and S, T, U */
    float *control;              /* ((l+1)(m+1)(n+1), 3): P_ijk at (i (m+1) + j)(n+1) + k */
} sf_sp_lattice;
/* Control points at rest (the identity). For a box [lo, hi]: origin lo, axes the diagonal
   matrix of hi - lo. The axes must be linearly independent. */
SFDEF sf_result sf_sp_lattice_init(sf_context *ctx, sf_sp_lattice *lat, int l, int m, int n,
                                   const float origin[3], const float axes[3][3]);
SFDEF sf_result sf_sp_lattice_deform(sf_context *ctx, const sf_sp_lattice *lat, const float *points, int n,
                                     float *out);
SFDEF void sf_sp_lattice_free(sf_sp_lattice *lat);

/* --- ray casting ------------------------------------------------------------------------------
   A bounding volume hierarchy over a mesh's triangles (binned SAH, at most 4 triangles a leaf).
   It copies what it needs, so the mesh may change or go after the build. */
typedef struct sf_bvh_node { float lo[3], hi[3]; int32_t first, count; } sf_bvh_node; /* count 0: inner node, children first and first + 1 */
typedef struct sf_bvh {
    int n_nodes, n_tris;
    sf_bvh_node *nodes;
    float *tri;                  /* (T, 9): corner 0, edge 0->1, edge 0->2, in leaf order */
    int32_t *face;               /* (T) the mesh face of each */
} sf_bvh;
typedef struct sf_ray_hit {
    float t;                     /* origin + t dir */
    int32_t face;
    float bary[3];               /* weights of the face's corners 0, 1, 2 */
} sf_ray_hit;
SFDEF sf_result sf_bvh_build(sf_context *ctx, const sf_mesh *m, sf_bvh *out);
SFDEF void sf_bvh_free(sf_bvh *b);
/* The nearest hit with 0 < t <= t_max (either side of a triangle; equal t: the lower face index).
   Returns 1 on a hit, 0 on a miss. */
SFDEF int sf_bvh_raycast(const sf_bvh *b, const float origin[3], const float dir[3], float t_max, sf_ray_hit *hit);
/* The nearest point of the mesh to p within max_dist (0: unbounded): returns 1 and fills hit (t =
   the distance, the face, the point's barycentric coordinates; equal distances: the lower face)
   or 0 when no triangle is that near. Depth-first, nearer child first, boxes pruned by distance. */
SFDEF int sf_bvh_nearest(const sf_bvh *b, const float p[3], float max_dist, sf_ray_hit *hit);

/* --- simulated depth scans --------------------------------------------------------------------
   A pinhole camera looking from position at target; one ray through the center of every stride-th
   pixel; image y runs downwards. Zeroed fields take the defaults of a Kinect-like sensor. */
typedef struct sf_camera {
    float position[3], target[3];
    float up[3];                 /* 0,0,0: (0, 1, 0), or (0, 0, 1) when looking along y */
    int width, height;           /* 0: 640 x 480 */
    float fov_y_degrees;         /* vertical field of view; 0: 45 */
} sf_camera;
typedef struct sf_scan_options {
    sf_camera camera;
    int stride;                  /* 0 or 1: every pixel */
    float max_depth;             /* 0: no limit */
} sf_scan_options;
/* The points seen, in pixel order. The hits are exact on the mesh: the same face and barycentric
   coordinates on a deformed copy of the mesh (sf_mesh_points_at) give the point's deformed place. */
typedef struct sf_scan {
    int n_points;
    float *points;               /* (n, 3) */
    float *normals;              /* (n, 3) unit face normals, facing the camera */
    int32_t *face;               /* (n) */
    float *bary;                 /* (n, 3) */
    int32_t *pixel;              /* (n) y * width + x */
} sf_scan;
/* The mesh is the one the BVH was built from (only used for the points; may be deformed since). */
SFDEF sf_result sf_depth_scan(sf_context *ctx, const sf_bvh *bvh, const sf_mesh *m, const sf_scan_options *opts,
                              sf_scan *out);
SFDEF void sf_scan_free(sf_scan *s);
/* A camera at a uniformly random direction around the cube, looking at its center, far enough that
   the cube's bounding sphere fits the vertical field of view (fov_y_degrees 0: 45). */
SFDEF void sf_camera_around(const sf_cube *cube, sf_rng *rng, float fov_y_degrees, sf_camera *cam);
/* out (n, 3) = the points with the given faces and barycentric coordinates on m. */
SFDEF sf_result sf_mesh_points_at(sf_context *ctx, const sf_mesh *m, const int32_t *face, const float *bary, int n,
                                  float *out);

/* --- marching cubes ---------------------------------------------------------------------------
   values (nx, ny, nz), z fastest, sample (i, j, k) at origin + (i, j, k) spacing. The surface
   encloses the region where value > iso (an occupancy grid: iso 0.5; a signed distance that is
   negative inside: pass -sdf and iso 0). The grid is treated as surrounded by outside values, so the
   mesh is always closed; each face's ambiguous case is decided by the bilinear saddle (the
   asymptotic decider), the same from both cells, so the mesh is watertight and every edge has
   exactly two triangles, oriented counter-clockwise seen from outside. For a voxel grid, origin =
   lo + h/2 and spacing = h. */
SFDEF sf_result sf_marching_cubes(sf_context *ctx, const float *values, int nx, int ny, int nz, float iso,
                                  const float origin[3], float spacing, sf_mesh *out);

/* ============================================================================================== */
/* === flow networks (F1/F2/S1/S2) ============================================================== */
/* ============================================================================================== */
#ifndef SF_NO_FLOW

/* The deformation-flow networks of Yumer & Mitra (seed 001, SPEC.md "Deformation flows"): an
   encoder of 5^3 convolutions (BatchNorm + LeakyReLU(0.2), 2x2x2 max pooling) over an R^3
   occupancy grid, a fully connected part joining the shape code (1536) with the K = 5 semantic
   intentions (512), and a decoder of upconvolutions (corner un-pooling + 5^3 convolution) that
   predicts a 3-channel flow at R^3. F2 adds skip connections and coarse flow predictions p8 and
   p16 that feed the finer levels; S1/S2 (synthesis baselines) output one occupancy logit per
   voxel instead. Layers are listed once (sf_flownet.layers) and that list drives parameter
   creation, the forward pass and `shapeflow flow info`. Parameter names follow PyTorch
   state_dict keys of tools/flow_models.py ("enc1.weight", "enc1_bn.running_var", ...), so
   weights trained there load here and back. */
typedef enum sf_flow_arch {
    SF_FLOW_F1_16 = 0, SF_FLOW_F2_16, SF_FLOW_F1_32, SF_FLOW_F2_32, SF_FLOW_S1_32, SF_FLOW_S2_32, SF_FLOW_ARCH_COUNT
} sf_flow_arch;
SFDEF const char *sf_flow_arch_name(sf_flow_arch arch);   /* "F2-32" */
SFDEF int sf_flow_arch_from_name(const char *name);       /* case-insensitive; -1 if unknown */

typedef enum sf_flow_layer_kind {
    SF_FLOW_CONV = 0,    /* 5^3 "same" convolution */
    SF_FLOW_UPCONV,      /* corner un-pooling + 5^3 convolution, fused (sf_upconv3d) */
    SF_FLOW_POOL,        /* 2x2x2 max pooling */
    SF_FLOW_UNPOOL,      /* corner un-pooling of a prediction that joins a concat */
    SF_FLOW_LINEAR,      /* fully connected (its input flattened) */
    SF_FLOW_CONCAT,      /* channels (or features) of up to 3 inputs joined */
    SF_FLOW_RESHAPE      /* a vector of C * r^3 values as a (C, r, r, r) grid */
} sf_flow_layer_kind;
enum { SF_FLOW_ROLE_NONE = 0, SF_FLOW_ROLE_OUTPUT, SF_FLOW_ROLE_P8, SF_FLOW_ROLE_P16 };

#define SF_FLOW_MAX_LAYERS 32
typedef struct sf_flow_layer {
    sf_flow_layer_kind kind;
    char name[16];       /* parameters NAME.weight, NAME.bias, NAME_bn.{weight,bias,running_mean,running_var} */
    int in[3], n_in;     /* value slots read: 0 is the voxel grid, 1 the intentions */
    int out;             /* slot written */
    int in_channels;     /* of the (first) input; LINEAR: the flattened input size */
    int channels;        /* output channels, or features of a vector */
    int res;             /* output grid resolution; 0 for vectors */
    int bn_act;          /* BatchNorm + LeakyReLU follow the layer */
    int role;            /* SF_FLOW_ROLE_*: the network's output or a coarse prediction */
    sf_tensor *w, *b, *gamma, *beta, *running_mean, *running_var;   /* NULL where none */
} sf_flow_layer;

typedef struct sf_flownet_options {
    int he_init;          /* 1: He normal weights; 0 (default): N(0, init_variance), the paper's */
    float init_variance;  /* default 0.015 (the paper's sigma^2) */
    uint64_t seed;        /* initialization stream */
    float bn_momentum;    /* default 0.1 (PyTorch's) */
    float leaky_slope;    /* default 0.2 (the paper's) */
    int inference;        /* 1: parameters without gradients and left zero, to be loaded (a model
                             for inference only: no 40M-float gradient buffers touched) */
    int zero_output;      /* 1: the prediction layers (output, p8, p16) start at zero weights, so
                             the untrained network predicts no flow (the identity) instead of
                             flows of about one cube edge; not the paper's */
} sf_flownet_options;

typedef struct sf_flownet {
    sf_flow_arch arch;
    int res;              /* input and output grid: 16 or 32 */
    int n_intentions;     /* K = 5 */
    int out_channels;     /* 3 (flow) or 1 (occupancy logit) */
    int n_layers, n_slots;
    sf_flow_layer layers[SF_FLOW_MAX_LAYERS];
    sf_params params;     /* trained: weights, biases, BatchNorm gamma and beta */
    sf_params buffers;    /* BatchNorm running mean and variance (checkpointed, not trained) */
    float bn_momentum, leaky_slope;
} sf_flownet;

/* The tensors of one forward pass: out (N, out_channels, R, R, R); p8 (N, 3, 8, 8, 8) and
   p16 (N, 3, 16, 16, 16) for the F2/S2 networks that have them, else NULL. */
typedef struct sf_flownet_output {
    sf_tensor *out, *p8, *p16;
} sf_flownet_output;

SFDEF sf_result sf_flownet_init(sf_context *ctx, sf_flownet *net, sf_flow_arch arch, const sf_flownet_options *opts);
/* Only the layer list (shapes, names, parameter counts), nothing allocated: for inspection. */
SFDEF sf_result sf_flownet_layout(sf_context *ctx, sf_flownet *net, sf_flow_arch arch);
SFDEF void sf_flownet_free(sf_flownet *net);
/* voxels (N, 1, R, R, R), intentions (N, K). training: BatchNorm with batch statistics (and
   running updates), else with the running ones; a batch of one has no variance across samples,
   so there the fully connected BatchNorms use their running statistics even when training
   (the convolutional ones still normalize over the voxels). */
SFDEF sf_result sf_flownet_forward(sf_tape *t, sf_flownet *net, sf_tensor *voxels, sf_tensor *intentions,
                                   int training, sf_flownet_output *out);
/* Flow networks: the dense Euclidean loss, mean squared error over every voxel and component
   (voxels that no point touched have target 0), plus for F2 the same loss of p16 and p8 against
   the target averaged over 2^3 and 4^3 blocks. Synthesis networks: binary cross-entropy of the
   logits against the target occupancy in [0, 1] (S2's coarse branches are not supervised).
   target (N, out_channels, R, R, R) -> scalar. */
SFDEF sf_tensor *sf_flownet_loss(sf_tape *t, const sf_flownet *net, const sf_flownet_output *out, sf_tensor *target);
/* Parameters (trained values) of one layer, and of a whole network, from the layer list. */
SFDEF size_t sf_flow_layer_num_params(const sf_flow_layer *l);
SFDEF size_t sf_flownet_num_params(const sf_flownet *net);
/* Everything a checkpoint holds, params then buffers, as one sf_params view over the net's own
   tensors (for sf_checkpoint_save / sf_checkpoint_load); release frees only the view. */
SFDEF sf_result sf_flownet_state(sf_context *ctx, const sf_flownet *net, sf_params *view);
SFDEF void sf_flownet_state_release(sf_params *view);

#endif /* SF_NO_FLOW */

/* ============================================================================================== */
/* === training ================================================================================= */
/* ============================================================================================== */
#ifndef SF_NO_TRAINING

/* A training loop for any model (sf_trainer): the caller supplies a batch source and a loss, the
   trainer owns the tape, the optimizer, the learning-rate schedule, gradient clipping, the step
   loop, validation, checkpoints (last and best, atomic), exact resume, early stopping, a stop
   flag, progress and a JSON-lines log, and data-parallel replicas through ctx->allreduce.

   One step of a run with R replicas (ctx->n_replicas) and M micro-batches a step (accumulate):
       for m in 0..M-1: batch(shard = replica * M + m of R * M); loss; backward
       gradients: summed over the micro-batches in order, summed over the replicas by allreduce,
                  times 1 / (R M)   (each shard's loss is a mean, so this is the global mean)
       non-finite loss or gradient: the run ends with an error, nothing is saved
       clipping by global norm; the optimizer's step at the epoch's scheduled rate
       buffers (e.g. BatchNorm statistics): averaged over the replicas
   One process with M = R gives the same bits as R replicas with M = 1 when allreduce adds in
   rank order (tested). Replica 0 alone writes checkpoints and the log and calls progress. */

#define SF_TRAIN_MAX_METRICS 8
/* Named scalars a loss or a validation reports (names must live until the callback returns). */
typedef struct sf_train_metrics {
    int n;
    const char *names[SF_TRAIN_MAX_METRICS];
    double values[SF_TRAIN_MAX_METRICS];
} sf_train_metrics;
/* Adds (or, for a name already there, replaces) a metric; beyond SF_TRAIN_MAX_METRICS it is ignored. */
SFDEF void sf_train_metric(sf_train_metrics *m, const char *name, double value);

/* What the batch source and the loss are asked for. The source must fill its inputs from these
   numbers alone, so that a run can be replayed and resumed to the bit. */
typedef struct sf_train_batch {
    int64_t step;        /* global step, from 0 */
    int epoch;           /* step / steps_per_epoch */
    int index;           /* step % steps_per_epoch */
    int shard, n_shards; /* this micro-batch's part of the global batch: replica * M + m of R * M */
    uint64_t seed;       /* a seed for this (run seed, step, shard), for augmentation or dropout */
} sf_train_batch;

typedef sf_result (*sf_train_batch_fn)(void *user, sf_context *ctx, const sf_train_batch *b);
/* Builds the forward pass on the tape and returns the scalar loss (NULL on error, message in the
   context); metrics (zeroed for each call) may receive named values. */
typedef sf_tensor *(*sf_train_loss_fn)(void *user, sf_tape *t, const sf_train_batch *b, sf_train_metrics *metrics);
/* Evaluates on this replica's share of the validation data (b->shard of b->n_shards, here the
   replicas); the tape records nothing. Lower *val_loss is better. */
typedef sf_result (*sf_train_validate_fn)(void *user, sf_tape *t, const sf_train_batch *b, double *val_loss,
                                          sf_train_metrics *metrics);

typedef enum sf_train_event { SF_TRAIN_EVENT_STEP = 0, SF_TRAIN_EVENT_VALIDATION } sf_train_event;
typedef struct sf_train_progress {
    sf_train_event event;
    int64_t step;            /* steps done */
    int64_t total_steps;     /* by the step and epoch budgets; -1 when only time bounds the run */
    int epoch;
    double loss;             /* this step's loss (the mean over shards) */
    double grad_norm;        /* before clipping */
    float lr;
    double val_loss, best_val_loss;  /* validation events; best so far (INFINITY before any) */
    int improved;            /* validation: a new best */
    double samples_per_s;    /* over this run (all replicas) */
    double elapsed_s;        /* training time, over all resumes */
    double eta_s;            /* estimated seconds left; -1 if unknown */
    const sf_train_metrics *metrics;
} sf_train_progress;
/* Return non-zero to stop the run at this step boundary (a checkpoint is saved). */
typedef int (*sf_train_progress_fn)(void *user, const sf_train_progress *p);

typedef enum sf_train_stop {
    SF_TRAIN_RUNNING = 0,
    SF_TRAIN_STOP_STEPS,     /* max_steps reached */
    SF_TRAIN_STOP_EPOCHS,    /* max_epochs reached */
    SF_TRAIN_STOP_TIME,      /* max_minutes used */
    SF_TRAIN_STOP_EARLY,     /* patience validations without improvement */
    SF_TRAIN_STOP_REQUESTED  /* the stop flag or the progress callback */
} sf_train_stop;
SFDEF const char *sf_train_stop_name(sf_train_stop s);   /* "steps", "epochs", "time", "early", "requested" */

/* Valid when zeroed, except that params, batch, loss, steps_per_epoch and one budget are needed. */
typedef struct sf_trainer_options {
    sf_params *params;               /* trained */
    sf_params *buffers;              /* optional: checkpointed, not trained (BatchNorm statistics) */
    sf_train_batch_fn batch;
    sf_train_loss_fn loss;
    sf_train_validate_fn validate;   /* optional */
    sf_train_progress_fn progress;   /* optional, every step and validation */
    void *user;                      /* first argument of every callback */
    int steps_per_epoch;             /* > 0 */
    int batch_size;                  /* samples per micro-batch, for samples/s; 0: 1 */
    int accumulate;                  /* micro-batches per step and replica; 0: 1 */
    /* budget: whichever ends first; at least one must be set */
    int max_epochs;
    int64_t max_steps;
    double max_minutes;              /* training time over all resumes */
    /* optimizer */
    sf_optimizer_kind optimizer;     /* 0: Adam */
    sf_adam_options adam;
    sf_sgd_options sgd;
    sf_lr_schedule schedule;         /* by epoch; n == 0: the optimizer's lr throughout */
    int warmup_steps;                /* the rate rises linearly over the first steps (0: none) */
    float clip_norm;                 /* max global gradient norm; 0: no clipping */
    /* validation, checkpoints */
    int val_every;                   /* steps between validations; 0: at the end of each epoch */
    int patience;                    /* stop after this many validations without a new best; 0: never */
    const char *checkpoint_path;     /* the last state: at checkpoint_every, validations, the end */
    const char *best_path;           /* the state of the best validation so far */
    int checkpoint_every;            /* steps; 0: only at validations and at the end */
    int resume;                      /* 1: continue from checkpoint_path when it exists */
    const char *const *meta;         /* extra metadata in every checkpoint: {key, value, ...} */
    int n_meta;
    /* log, stop, seed, clock */
    sf_write_fn log;                 /* JSON lines: each logged step and each validation */
    void *log_user;
    int log_every;                   /* steps between logged steps; 0: every step */
    const volatile sig_atomic_t *stop;   /* non-zero (a SIGINT handler may set it): the run ends at
                                        the next step boundary, with the last checkpoint saved */
    uint64_t seed;                   /* of sf_train_batch.seed */
    double (*clock)(void *user);     /* seconds, monotonic; NULL: built in (clock_gettime, or time()) */
} sf_trainer_options;

typedef struct sf_trainer {
    sf_trainer_options opts;
    sf_context *ctx;
    sf_tape tape;
    sf_optimizer opt;
    sf_params state;                 /* view: params, then buffers (what a checkpoint holds) */
    float **acc;                     /* per parameter, when a step has several micro-batches */
    float *reduce;                   /* small vector reduced once a step */
    int64_t step;                    /* steps done */
    int64_t best_step;               /* step of the best validation (-1: none) */
    double best_val;                 /* INFINITY before any validation */
    int bad_evals;                   /* validations since the best */
    int resumed;                     /* 1: init continued from checkpoint_path */
    double elapsed;                  /* training seconds over all resumes */
    double last_loss, last_val;
    sf_train_stop stop_reason;
} sf_trainer;

/* Checks the options, makes the optimizer and the tape and, with resume, loads checkpoint_path
   (parameters, buffers, optimizer moments, step, best so far, bad evaluations, elapsed time; a
   checkpoint of another model, another seed or another epoch length is refused, and nothing is
   changed). */
SFDEF sf_result sf_trainer_init(sf_context *ctx, sf_trainer *tr, const sf_trainer_options *opts);
/* Trains until a budget ends, early stopping, a stop request or an error. SF_OK with
   tr->stop_reason set, or an error (the last checkpoint on disk is left as it was). */
SFDEF sf_result sf_trainer_run(sf_trainer *tr);
/* The full state as a checkpoint (parameters, buffers, optimizer, trainer metadata). */
SFDEF sf_result sf_trainer_save_to_func(sf_trainer *tr, sf_write_fn fn, void *user);
SFDEF sf_result sf_trainer_load_memory(sf_trainer *tr, const void *data, size_t size, const char *name);
#ifndef SF_NO_STDIO
SFDEF sf_result sf_trainer_save(sf_trainer *tr, const char *path);   /* atomic */
#endif
SFDEF void sf_trainer_release(sf_trainer *tr);
/* A seeded permutation of [0, n) for an epoch (Fisher-Yates on PCG32 (seed, epoch)): batch
   sources draw their samples through it, so epochs differ and replay the same. */
SFDEF void sf_train_permutation(uint64_t seed, int epoch, int n, int32_t *perm);

#endif /* SF_NO_TRAINING */

/* ============================================================================================== */
/* === datasets ================================================================================= */
/* ============================================================================================== */
#ifndef SF_NO_DATASETS

/* --- procedural shapes ------------------------------------------------------------------------
   A stand-in for ShapeNet and Yumer et al.'s semantic controllers (seed 001, SPEC.md "Deformation
   flows", Data): four categories, each a parametric template assembled from closed parts
   (generalized cylinders: superellipse cross-sections swept along a spine, capped at both ends;
   parts overlap as CAD parts do). Every shape lives in the category cube [-0.5, 0.5]^3 with +y up
   and +x forward (the car's and the airplane's nose, the shoe's toe, the chair's front); z is the
   width or the span.
   Fixed topology: a (category, variant) always gives the same vertices and faces, whatever the
   parameters, so a change of parameters only moves vertices and the vertex (or any face and
   barycentric coordinates) of one shape corresponds exactly to the same on another. */
typedef enum sf_shape_category {
    SF_SHAPE_CAR = 0, SF_SHAPE_SHOE, SF_SHAPE_CHAIR, SF_SHAPE_AIRPLANE, SF_SHAPE_CATEGORY_COUNT
} sf_shape_category;
#define SF_SHAPE_MAX_PARAMS 24
#define SF_SHAPE_MAX_PARTS 16
#define SF_SHAPE_VARIANTS 3
#define SF_FLOW_ATTRIBUTES 5     /* K: semantic attributes a category (the intention vector's length) */
#define SF_FLOW_LEVELS 6         /* severity levels 0..5, so 5 steps an attribute */

typedef struct sf_shape_params {
    int category;                /* sf_shape_category */
    int variant;                 /* 0 .. SF_SHAPE_VARIANTS - 1 (sedan / hatchback / van, ...) */
    float value[SF_SHAPE_MAX_PARAMS];   /* in cube units or ratios, see sf_shape_param_name */
} sf_shape_params;

/* Where each part sits in the mesh: faces [first_face[p], first_face[p + 1]) and vertices
   likewise; parts never share vertices. */
typedef struct sf_shape_parts {
    int n_parts;
    int32_t first_face[SF_SHAPE_MAX_PARTS + 1];
    int32_t first_vertex[SF_SHAPE_MAX_PARTS + 1];
    char name[SF_SHAPE_MAX_PARTS][16];
} sf_shape_parts;

SFDEF const char *sf_shape_category_name(int category);            /* "car", ...; NULL if out of range */
SFDEF int sf_shape_category_from_name(const char *name);          /* -1 if unknown */
SFDEF int sf_shape_n_params(int category);
SFDEF const char *sf_shape_param_name(int category, int param);   /* "roof height", ... */
SFDEF const char *sf_shape_variant_name(int category, int variant);
/* The paper's names: car luxurious, sporty, compact, muscular, modern; shoe fashionable, durable,
   comfortable, feminine, active; chair comfortable, ergonomic, elegant, antique, sturdy; airplane
   fighter, fast, stealth, sleek, civilian. */
SFDEF const char *sf_shape_attribute_name(int category, int attribute);
SFDEF int sf_shape_attribute_from_name(int category, const char *name);   /* -1 if unknown */
/* How far attribute a moves parameter j over its whole range (level 0 to level 5), in the
   parameter's units: the mapping the README's attribute table prints. */
SFDEF float sf_shape_attribute_delta(int category, int attribute, int param);
/* The cube every shape of the category fits at every level: [-0.5, 0.5]^3. */
SFDEF void sf_shape_category_cube(int category, sf_cube *cube);

/* A random shape of the category: a variant, then each parameter uniformly in its range (the
   variant's, where it has its own). Deterministic for a given rng state. */
SFDEF sf_result sf_shape_sample(sf_context *ctx, int category, sf_rng *rng, sf_shape_params *out);
/* The shape at severity `level` (0..5, fractions allowed) of one attribute: each parameter moves
   along the attribute's direction, linearly in the level, with the sampled shape at level 2.5.
   Level 0 is "least", level 5 "most" of the attribute. */
SFDEF sf_result sf_shape_at_level(sf_context *ctx, const sf_shape_params *base, int attribute, float level,
                                  sf_shape_params *out);
/* The triangle mesh (5k to 40k triangles, closed parts, outward-facing). parts may be NULL.
   If out already holds a mesh of the same (category, variant) its arrays are reused, so a loop
   over levels allocates once (normals, when it has them, are recomputed; colors dropped);
   otherwise pass a zeroed sf_mesh. */
SFDEF sf_result sf_shape_build(sf_context *ctx, const sf_shape_params *p, sf_mesh *out, sf_shape_parts *parts);


/* --- the flow dataset ---------------------------------------------------------------------------
   Training pairs (shape at level s, intention, flow to level s +- 1) of one category, for three
   input types, with augmentation, stored in safetensors shards that PyTorch reads too.
   A pair of attribute a from level s to s + 1 has the intention 0.5 everywhere and 1 at a
   ("more"); from s + 1 to s it has 0 at a ("less"). So per shape: 5 attributes x 5 steps x 2
   directions = 50 pairs, each for every input type and augmented copy.
   The cube is the category cube for every input type (sf_shape_category_cube): it does not
   depend on what a scan missed, so a scan's target is the very flow of its mesh.
   The target flow is fitted once per (shape, attribute, step, direction) with sf_ffd_fit from
   n_fit_points surface samples (face, barycentric) of the source shape and the same (face,
   barycentric) on the target shape, exact under the fixed topology; every input type and every
   augmented copy reuses it. The deformed place of a point-set or scan point comes the same way
   from its face and barycentric coordinates on the deformed mesh: exact, where the paper moved
   each scan point with its nearest point on the shape. */
enum { SF_FLOW_DATA_MESH = 0, SF_FLOW_DATA_POINTS = 1, SF_FLOW_DATA_SCAN = 2, SF_FLOW_DATA_TYPE_COUNT = 3 };
enum { SF_FLOW_SPLIT_TRAIN = 0, SF_FLOW_SPLIT_VAL = 1, SF_FLOW_SPLIT_TEST = 2 };
/* augmentation of a sample: none; a part left out of the input (the target is the whole shape's
   flow); the input and the flow turned a quarter turns about +y and shifted by whole voxels
   (exact: the lattice maps onto itself and both bases are symmetric); the point set jittered */
enum { SF_FLOW_AUG_NONE = 0, SF_FLOW_AUG_PART_REMOVED = 1, SF_FLOW_AUG_MOVED = 2, SF_FLOW_AUG_JITTER = 3 };
SFDEF const char *sf_flow_data_type_name(int type);       /* "mesh", "points", "scan" */
SFDEF const char *sf_flow_split_name(int split);          /* "train", "val", "test" */

typedef struct sf_flow_data_options {
    int res;                     /* lattice and voxel grid R: 16, 32 or 64; 0: 32 */
    sf_ffd_basis basis;          /* of the fitted flows (bspline default) */
    int types;                   /* bit mask of 1 << SF_FLOW_DATA_*; 0: all three */
    int augment;                 /* augmented copies of each training and validation sample (the paper: 7) */
    int n_points;                /* point-set samples, and evaluation points of a test or validation sample; 0: 2048 */
    int n_train_eval;            /* evaluation points of a training sample (for kNN baselines); 0: 256, negative: none */
    int n_fit_points;            /* surface samples a fit; 0: 4096 */
    int n_cameras;               /* scan cameras a shape (each scan sample uses one); 0: 6 */
    int scan_stride;             /* one ray every stride pixels of a 640 x 480 sensor; 0: 4 */
    float jitter;                /* standard deviation of point jitter, in cube edges; 0: 0.004 */
    int n_shapes;                /* shapes in the category (the split is over these); 0: 400 */
    uint64_t seed;
    sf_ffd_fit_options fit;      /* smoothness 0 here means 0.03 (negative: none); see below */
} sf_flow_data_options;

/* The options with every default filled in and checked (what a dataset's manifest records). */
SFDEF sf_result sf_flow_data_options_resolve(sf_context *ctx, const sf_flow_data_options *in, sf_flow_data_options *out);

/* The split of shape `shape_id` of n_shapes: a seeded permutation puts 20% in test, then 10% of
   the rest in validation, the rest in train. Whole shapes only, so no shape is in two splits. */
SFDEF int sf_flow_split_of(uint64_t seed, int category, int n_shapes, int shape_id);
/* The same for every shape at once (split (n_shapes)), in O(n log n) instead of n times O(n). */
SFDEF sf_result sf_flow_splits(sf_context *ctx, uint64_t seed, int category, int n_shapes, int32_t *split);
/* The base shape of (seed, category, shape_id): sf_shape_sample on its own stream. */
SFDEF sf_result sf_flow_base_shape(sf_context *ctx, uint64_t seed, int category, int shape_id, sf_shape_params *out);

/* Samples in memory, growing as shapes are added; then written as one shard. Occupancy is
   bit-packed: bit k (least significant first) of byte j is voxel 8 j + k, voxels in the grid's
   order (x slowest); samples share rows (a sample's input is occupancy[occupancy_index] moved
   by its transform). Flows are stored sparse: a mask of the lattice vertices that some fit
   point touched (the others are exactly zero), and float16 (3) values for the set bits in
   order; the sample's target is flow[flow_index] turned and shifted by its transform. */
typedef struct sf_flow_samples {
    int res, category, split, n, n_flows, n_occupancy;
    size_t n_values, n_eval;     /* rows of values and of evaluation points */
    unsigned char *occupancy;    /* (n_occupancy, R^3 / 8) */
    int32_t *occupancy_index;    /* (n) */
    float *intention;            /* (n, 5) */
    int32_t *flow_index;         /* (n) */
    int32_t *transform;          /* (n, 4): quarter turns about +y, shift x, y, z in voxels */
    int32_t *info;               /* (n, 7): category, shape id, attribute, source level, direction
                                    (+1 more, -1 less), data type, augmentation */
    float *eval_residual;        /* (n) mean |fitted FFD(p) - p'| over the eval points (-1: none) */
    int64_t *eval_offset;        /* (n + 1) rows of eval_src / eval_dst of each sample (augmented: none) */
    float *eval_src, *eval_dst;  /* (n_eval, 3) the input's points and their deformed places */
    unsigned char *flow_mask;    /* (n_flows, R^3 / 8) */
    int64_t *flow_offset;        /* (n_flows + 1) rows of flow_values */
    uint16_t *flow_values;       /* (n_values, 3) float16 */
    float *fit_rms;              /* (n_flows) rms fit residual over the fit points */
    float *step_mean;            /* (n_flows) mean |p' - p| over the fit points */
    size_t cap, cap_flows, cap_values, cap_eval, cap_occupancy;
} sf_flow_samples;
SFDEF void sf_flow_samples_free(sf_flow_samples *s);
/* Appends all of src to dst (same res, category and split), fixing the indices and offsets: how
   shapes generated in parallel join one shard. */
SFDEF sf_result sf_flow_samples_append(sf_context *ctx, sf_flow_samples *dst, const sf_flow_samples *src);
/* Appends every sample of one shape (its split decides augmentation: test has none). */
SFDEF sf_result sf_flow_samples_add_shape(sf_context *ctx, sf_flow_samples *s, const sf_flow_data_options *opts,
                                          int category, int shape_id);
/* A shard: tensors "occupancy" U8, "occupancy_index" I32, "intention" F32, "flow_index" I32, "transform" I32, "info"
   I32, "eval_residual" F32, "eval_offset" I64, "eval_src" F32, "eval_dst" F32, "flow_mask" U8,
   "flow_offset" I64, "flow_values" F16, "fit_rms" F32, "step_mean" F32, and metadata "format"
   ("shapeflow-flow-shard/1"), "category", "split", "res", "basis", "lo", "hi". */
SFDEF sf_result sf_flow_samples_write_to_func(sf_context *ctx, const sf_flow_samples *s, sf_ffd_basis basis,
                                              sf_write_fn fn, void *user);
#ifndef SF_NO_STDIO
SFDEF sf_result sf_flow_samples_write(sf_context *ctx, const char *path, const sf_flow_samples *s, sf_ffd_basis basis); /* atomic */
#endif

/* A shard read back: the same arrays, validated (dtypes, shapes, offsets, indices, transforms,
   the masks' bit counts against the value rows), pointing into the file's bytes. */
typedef struct sf_flow_shard {
    int res, category, split, n, n_flows, n_occupancy;
    sf_ffd_basis basis;
    sf_cube cube;
    size_t n_eval;
    const unsigned char *occupancy, *flow_mask;
    const float *intention, *eval_residual, *eval_src, *eval_dst, *fit_rms, *step_mean;
    const int32_t *occupancy_index, *flow_index, *transform, *info;
    const int64_t *eval_offset, *flow_offset;
    const uint16_t *flow_values;
    sf_safetensors st;           /* internal */
    unsigned char *owned;        /* internal: the bytes, when loaded from a file or copied */
    void *aligned;               /* internal: aligned copies when the file's tensors are not */
} sf_flow_shard;
SFDEF sf_result sf_flow_shard_load_memory(sf_context *ctx, const void *data, size_t size, const char *name, sf_flow_shard *out);
#ifndef SF_NO_STDIO
SFDEF sf_result sf_flow_shard_load(sf_context *ctx, const char *path, sf_flow_shard *out);
#endif
SFDEF void sf_flow_shard_free(sf_flow_shard *sh);
/* Sample i as a network sees it: voxels (R^3) 0/1, intention (5), flow (3, R, R, R) in the
   network's channel layout; any output may be NULL. */
SFDEF sf_result sf_flow_shard_sample(sf_context *ctx, const sf_flow_shard *sh, int i, float *voxels, float *intention,
                                     float *flow);

/* The exact grid motion of the MOVED augmentation, for a (R, R, R, C) array (C = 1 occupancy,
   C = 3 vectors, whose x and z turn too): a quarter turn about +y maps vertex (a, b, c) to
   (c, b, R - 1 - a) and the vector (x, y, z) to (z, y, -x); then a shift by whole voxels with
   zeros coming in. */
SFDEF void sf_grid_move(int res, int channels, const float *in, int quarter_turns, const int shift[3], float *out);

/* --- test-time corruptions (Fig. 6 d, e) -------------------------------------------------------
   Both work on an input's voxel grid and hit the requested percentage of its filled voxels within
   one percentage point (the last sphere's radius, or the last hole's, is bisected to land).
   noise: solid spheres of radius ~ N(d / 20, d / 100) (d the points' bounding-box diagonal)
   centered at random points of `points`, until percent% extra voxels are filled.
   missing: holes around random points: every face whose centroid is within the hole's radius
   goes, until percent% of the filled voxels are gone. The mesh (for meshes) or the points with
   their faces (for point sets and scans: `point_face`) are re-voxelized without them. */
SFDEF sf_result sf_corrupt_noise(sf_context *ctx, sf_voxel_grid *g, const float *points, int n, float percent, sf_rng *rng,
                                 float *achieved_percent);
SFDEF sf_result sf_corrupt_missing(sf_context *ctx, const sf_mesh *m, const float *points, const int32_t *point_face, int n,
                                   int res, const sf_cube *cube, float percent, sf_rng *rng, sf_voxel_grid *out,
                                   float *achieved_percent);

#endif /* SF_NO_DATASETS */

/* ============================================================================================== */
/* === flow system: models, deform, kNN ========================================================= */
/* ============================================================================================== */
#if !defined(SF_NO_FLOW) && !defined(SF_NO_DATASETS)

/* What seed 001 delivers, as a user calls it: a trained network with everything needed to use it
   (sf_flow_model), one call that deforms a mesh, a point set or a scan by named intentions
   (sf_flow_deform), and the paper's kNN baseline (sf_flow_knn). */

/* --- models ------------------------------------------------------------------------------------
   A model file is a safetensors file with the network's parameters and BatchNorm statistics (the
   PyTorch state_dict names of sf_flownet) and the metadata strings
     "format" "shapeflow-flow-model/1", "arch" ("F2-32"), "res", "category" ("chair"),
     "attributes" (the K names in intention order, comma-separated), "basis", "lo" and "hi" (the
     cube, "x,y,z"), "convention" (the axes and grid order), "types" ("mesh,points,scan": the
     inputs trained on), "steps" (optimizer steps trained), "flow_unit" ("voxel": the network's
     flow is in lattice spacings, as flow train trains it; "cube": in cube units; absent: cube),
     "dataset" (the dataset's manifest,
     JSON: its seed and protocol), and whatever else the trainer adds (best step, validation error,
     fine-tuned from). */
typedef struct sf_flow_model {
    sf_flownet net;
    int category;                /* sf_shape_category */
    sf_ffd_basis basis;
    sf_cube cube;                /* the category cube: inputs are voxelized in it */
    int types;                   /* bit mask 1 << SF_FLOW_DATA_* of the inputs it was trained on */
    long long steps;             /* optimizer steps trained */
    float flow_unit;             /* cube units per unit of the network's flow output: the lattice
                                    spacing h (metadata "flow_unit" "voxel", what flow train uses:
                                    steps of a few percent of the cube are then about one unit, the
                                    scale Adam's steps suit) or 1 ("cube") */
    char dataset[1024];          /* the dataset's manifest (JSON), "" if unknown */
    sf_tape tape;                /* inference scratch, reused across calls */
} sf_flow_model;

/* A fresh model (weights by opts, see sf_flownet_options) for a category and basis. */
SFDEF sf_result sf_flow_model_init(sf_context *ctx, sf_flow_model *m, sf_flow_arch arch, int category, sf_ffd_basis basis,
                                   const sf_flownet_options *opts);
SFDEF void sf_flow_model_free(sf_flow_model *m);
/* extra: {key, value, ...} pairs added to the metadata (n_extra pairs). */
SFDEF sf_result sf_flow_model_save_to_func(sf_context *ctx, const sf_flow_model *m, const char *const *extra, int n_extra,
                                           sf_write_fn fn, void *user);
/* Checks the format, the architecture against the resolution, the category and its attribute
   names, the basis and the cube, then every tensor by name and shape. for_training 0: the
   parameters carry no gradient buffers (inference only). */
SFDEF sf_result sf_flow_model_load_memory(sf_context *ctx, const void *data, size_t size, const char *name, int for_training,
                                          sf_flow_model *out);
#ifndef SF_NO_STDIO
SFDEF sf_result sf_flow_model_save(sf_context *ctx, const char *path, const sf_flow_model *m, const char *const *extra,
                                   int n_extra);   /* atomic */
SFDEF sf_result sf_flow_model_load(sf_context *ctx, const char *path, int for_training, sf_flow_model *out);
#endif
/* A metadata value of a model file ("arch", "steps", ...) without loading the weights; NULL if
   absent. The string lives in st. */
SFDEF const char *sf_flow_model_meta(const sf_safetensors *st, const char *key);

/* Inference (BatchNorm with running statistics): voxels (n, R, R, R) 0/1, intentions (n, K) ->
   out (n, C, R, R, R), C = 3 (flow in cube units, the network's output times flow_unit, in the
   network's channel layout) or 1 (occupancy logit). */
SFDEF sf_result sf_flow_model_predict(sf_context *ctx, sf_flow_model *m, const float *voxels, const float *intentions, int n,
                                      float *out);

/* Plans the inference scratch for batches up to n (runs the network twice on an empty grid, so its
   arena has grown to one block and its pages are touched): a first deform after it runs at the
   steady speed instead of paying for about 90 MB of fresh pages (F2-32, n = 1). For engines that
   load a model once and deform often; optional. */
SFDEF sf_result sf_flow_model_prepare(sf_context *ctx, sf_flow_model *m, int n);

/* Intentions by name: "comfortable+,sturdy-" (a bare name means +) sets those attributes to 1
   (more) or 0 (less) and the others to 0.5 (no change), the dataset's convention. An unknown
   name is an error that lists the category's attributes. */
SFDEF sf_result sf_flow_intention_parse(sf_context *ctx, int category, const char *spec, float intention[SF_FLOW_ATTRIBUTES]);

/* The occupancy a network sees for an input, in the category cube at resolution res: a mesh's
   surface, or the points of a point set or scan (as the dataset made them). voxels (R^3) 0/1;
   *n_outside counts the points (vertices) outside the cube, which are not seen (may be NULL). */
SFDEF sf_result sf_flow_input_voxels(sf_context *ctx, const sf_mesh *input, int as_points, int res, const sf_cube *cube,
                                     float *voxels, int *n_outside);

/* --- deform -------------------------------------------------------------------------------------
   The whole system in one call: voxelize the input in the model's cube, predict the flow for the
   intention, deform the full-detail input by FFD with it; steps > 1 feeds each output back in
   (the paper's Fig. 5). */
enum { SF_FLOW_WARN_EMPTY = 1,     /* no voxel occupied: the network sees nothing */
       SF_FLOW_WARN_FULL = 2,      /* more than half the cube occupied: far from any training shape */
       SF_FLOW_WARN_OUTSIDE = 4 }; /* some points lie outside the cube: unseen, and they do not move */
#define SF_FLOW_MAX_STEPS 64
typedef struct sf_flow_deform_options {
    float intention[SF_FLOW_ATTRIBUTES];   /* all zero: every attribute 0.5 (no change asked) */
    int steps;                   /* 0: 1 */
    int as_points;               /* 1: voxelize the vertices as a point set even when there are faces */
    sf_flow_field *flows;        /* optional: receives each step's flow (steps fields, zeroed or of
                                    the model's lattice; the caller frees them) */
} sf_flow_deform_options;
typedef struct sf_flow_deform_report {
    int warnings;                /* SF_FLOW_WARN_* seen at any step */
    float occupancy;             /* fraction of the cube occupied at the first step */
    int n_outside;               /* points outside the cube at the first step */
    double max_displacement;     /* largest move of a point over all steps, in cube units */
    double seconds_voxelize, seconds_network, seconds_ffd;
} sf_flow_deform_report;
/* input: moved in place (normals recomputed when it has them). report may be NULL. A non-finite
   flow is an error and leaves the input as it was after the last good step. */
SFDEF sf_result sf_flow_deform(sf_context *ctx, sf_flow_model *m, sf_mesh *input, const sf_flow_deform_options *opts,
                               sf_flow_deform_report *report);

/* --- kNN baseline (seed 001, Sec. 5.1) -----------------------------------------------------------
   A database of inputs (point sets) with their intentions and an id for their target flow. A query
   finds, among entries of exactly the same intention, the k with the smallest distance
       d(Q, E) = mean over q in Q of min over e in E |q - e|
   (the average nearest-point distance from the query's points to the entry's; at most
   max_query_points of the query's points are used). Each entry's points
   are stored as an implicit k-d tree (median splits), so a nearest point costs O(log n); entries
   are visited in order of their centroid's distance to the query's; once k are found, an entry
   whose bounding box alone puts the query farther than the k-th best is skipped, and an entry's
   sum is abandoned as soon as it exceeds the k-th best, so the answer is exact and most entries
   cost a few box distances. The flows are the caller's (ids); the blend weights are 1 / d, normalized. */
typedef struct sf_flow_knn {
    int max_query_points;        /* a query uses at most this many of its points, evenly spread
                                    (0: 256; negative: all): the mean over 256 points of 2,048 moves
                                    a distance by a few percent and makes a query 8 times faster */
    int n_entries, cap_entries;
    int64_t n_points, cap_points;
    int64_t *offset;             /* (n_entries + 1) into points */
    float *points;               /* (n_points, 3) each entry's points in k-d order */
    unsigned char *axis;         /* (n_points) split axis of each k-d node */
    float *centroid;             /* (n_entries, 3) */
    float *box;                  /* (n_entries, 6) each entry's bounding box, lo then hi */
    float *intention;            /* (n_entries, K) */
    int64_t *id;                 /* (n_entries) */
} sf_flow_knn;
typedef struct sf_flow_knn_result {
    int n;                       /* found: min(k, entries of that intention) */
    int64_t id[64];
    float distance[64];          /* ascending */
    float weight[64];            /* 1 / distance, normalized to sum 1 (an exact match takes all) */
    long long visited, abandoned;   /* entries of the intention, and how many were cut short */
} sf_flow_knn_result;
SFDEF sf_result sf_flow_knn_add(sf_context *ctx, sf_flow_knn *db, const float *points, int n,
                                const float intention[SF_FLOW_ATTRIBUTES], int64_t id);
/* k in [1, 64]. */
SFDEF sf_result sf_flow_knn_query(sf_context *ctx, const sf_flow_knn *db, const float *points, int n,
                                  const float intention[SF_FLOW_ATTRIBUTES], int k, sf_flow_knn_result *out);
SFDEF void sf_flow_knn_free(sf_flow_knn *db);

#endif /* !SF_NO_FLOW && !SF_NO_DATASETS */

/* ============================================================================================== */
/* === pictures ================================================================================= */
/* ============================================================================================== */
#ifndef SF_NO_PICTURES

/* 8-bit images, rows top to bottom, channels interleaved: 1 gray, 3 RGB, 4 RGBA. */
typedef struct sf_image {
    int width, height, channels;
    unsigned char *pixels;       /* (height, width, channels) */
} sf_image;
#define SF_IMAGE_MAX_SIDE 16384
SFDEF sf_result sf_image_alloc(sf_context *ctx, sf_image *img, int width, int height, int channels); /* zeroed */
SFDEF void sf_image_free(sf_image *img);

/* --- PNG ----------------------------------------------------------------------------------------
   8-bit gray, RGB or RGBA, non-interlaced. The pixels go through PNG's row filters (per row the
   one of the five with the smallest sum of absolute values) and a zlib stream compressed with
   LZ77 (32 KB window, hash chains, one step of lazy matching) and deflate's Huffman codes (RFC
   1951: each block of 64k tokens with its own dynamic codes, or the fixed ones when smaller),
   then CRC-32 (PNG) and Adler-32 (zlib) checks. stride: bytes from one row to the next (0: width x channels). */
SFDEF sf_result sf_png_write_to_func(sf_context *ctx, sf_write_fn fn, void *user, int width, int height, int channels,
                                     const unsigned char *pixels, int stride);
SFDEF sf_result sf_image_png_to_func(sf_context *ctx, const sf_image *img, sf_write_fn fn, void *user);
#ifndef SF_NO_STDIO
SFDEF sf_result sf_png_write(sf_context *ctx, const char *path, int width, int height, int channels,
                             const unsigned char *pixels, int stride);   /* atomic */
SFDEF sf_result sf_image_save_png(sf_context *ctx, const char *path, const sf_image *img);   /* atomic */
#endif

/* --- color maps ---------------------------------------------------------------------------------
   viridis: t in [0, 1] (clamped; NaN gives gray) through matplotlib's viridis, for error heat maps.
   xyz: a point of the cube to a smooth, distinct color (each axis drives one channel), for
   correspondence transfer: color X by its positions, carry the colors to Y by the map. */
SFDEF void sf_colormap_viridis(float t, unsigned char rgb[3]);
SFDEF void sf_colormap_xyz(const float p[3], const sf_cube *cube, unsigned char rgb[3]);
/* Per-vertex RGBA colors (allocates m->colors when missing): by position in cube (NULL: the mesh's
   shape cube), by normal (n / 2 + 1/2, computed when missing), or by values (V) through viridis
   over [lo, hi] (lo == hi: the values' own range). */
SFDEF sf_result sf_mesh_color_by_xyz(sf_context *ctx, sf_mesh *m, const sf_cube *cube);
SFDEF sf_result sf_mesh_color_by_normal(sf_context *ctx, sf_mesh *m);
SFDEF sf_result sf_mesh_color_by_values(sf_context *ctx, sf_mesh *m, const float *values, float lo, float hi);

/* --- software rasterizer ------------------------------------------------------------------------
   Triangle meshes with a z-buffer (flat or smooth shading: Lambert from a headlight and a fill
   light, ambient, a rim term; two-sided), point sets (a mesh without faces, or with point_cloud)
   as depth-tested splats shaded as small spheres, per-vertex colors, orthographic or perspective
   projection, supersampled antialiasing, and an optional voxel grid / lattice and flow arrows.
   The camera orbits the frame's center at azimuth (about the up axis) and elevation, far enough
   that the frame's bounding sphere fills the picture; or pass an explicit sf_camera. */
typedef enum sf_shading { SF_SHADE_SMOOTH = 0, SF_SHADE_FLAT = 1 } sf_shading;
typedef struct sf_render_options {
    int width, height;           /* 0: 800 x 600 (per panel) */
    int supersample;             /* samples per pixel along each axis (1..4); 0: 2 */
    float azimuth, elevation;    /* degrees; both 0 (and not exact_view): 35, 20 */
    int exact_view;              /* 1: use azimuth and elevation as given, even 0, 0 */
    int up_axis;                 /* 0: +y is up (default), 1: +z is up */
    int perspective;             /* 0: orthographic */
    float fov_y_degrees;         /* perspective; 0: 30 */
    const sf_camera *camera;     /* explicit perspective camera (position, target, up, fov_y) */
    const sf_cube *frame;        /* frame this cube instead of the shape's bounds */
    sf_shading shading;
    int point_cloud;             /* 1: draw the vertices as points even when there are faces */
    float point_radius;          /* in output pixels; 0: about 0.4% of the picture, at least 1.2 */
    unsigned char color[3];      /* albedo without vertex colors; 0,0,0: a light gray-blue */
    unsigned char background[3]; /* 0,0,0: white */
    int black_background;        /* 1: background as given even when 0,0,0 */
    int grid_res;                /* > 0: the frame cube's outline and an R-grid on its three back faces */
    const sf_flow_field *flow;   /* arrows from lattice vertices along their displacements (at most
                                    8 an axis, colored by length through viridis) */
} sf_render_options;
/* One picture (3 channels). */
SFDEF sf_result sf_render(sf_context *ctx, const sf_mesh *m, const sf_render_options *opts, sf_image *out);
/* n shapes side by side in one picture (n x width wide), all framed by one cube (opts->frame, or
   the union of their bounds), so that before and after compare. */
SFDEF sf_result sf_render_panels(sf_context *ctx, const sf_mesh *const *meshes, int n, const sf_render_options *opts,
                                 sf_image *out);
/* A vertical viridis bar from lo (bottom) to hi (top) at (x, y, w, h), with both values written
   beside it in a small built-in font, for heat maps. */
SFDEF void sf_image_colorbar(sf_image *img, int x, int y, int w, int h, float lo, float hi);
/* Text in a 5 x 7 pixel font scaled by `scale` (digits, letters, a few signs; others are blank). */
SFDEF void sf_image_text(sf_image *img, int x, int y, int scale, const char *text, const unsigned char rgb[3]);

/* --- SVG plots ----------------------------------------------------------------------------------
   Line charts (loss curves, PCK curves) with axes, ticks, grid, a legend, linear or log axes; or,
   with n_groups > 0, a grouped bar chart (one group of bars per category, one color per group),
   for error tables. Points that are NaN, infinite, or not positive on a log axis are skipped. */
typedef struct sf_plot_series {
    const char *name;
    const double *x, *y;         /* n points; x NULL: 0, 1, 2, ... */
    int n;
    int dashed;
} sf_plot_series;
typedef struct sf_plot {
    const char *title, *xlabel, *ylabel;
    int width, height;           /* 0: 640 x 420 */
    int logx, logy;
    const sf_plot_series *series;
    int n_series;
    const char *const *categories;   /* bar charts: (n_categories) labels along x */
    int n_categories;
    const char *const *groups;       /* (n_groups) legend entries */
    int n_groups;
    const double *values;            /* (n_categories, n_groups) */
    int fixed_y;                     /* 1: the y axis spans [ymin, ymax] */
    double ymin, ymax;
} sf_plot;
SFDEF sf_result sf_svg_plot_to_func(sf_context *ctx, const sf_plot *plot, sf_write_fn fn, void *user);
#ifndef SF_NO_STDIO
SFDEF sf_result sf_svg_plot(sf_context *ctx, const char *path, const sf_plot *plot);   /* atomic */
#endif

#endif /* SF_NO_PICTURES */

#endif /* SHAPEFLOW_H */

/* ============================================================================================== */
/* ============================== IMPLEMENTATION ================================================ */
/* ============================================================================================== */
#ifdef SHAPEFLOW_IMPLEMENTATION
#ifndef SHAPEFLOW_IMPLEMENTATION_DONE
#define SHAPEFLOW_IMPLEMENTATION_DONE

#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <string.h>
#include <float.h>
#include <limits.h>

#include <stdlib.h> /* qsort, strtoll; malloc unless overridden */
#ifndef SF_MALLOC
#define SF_MALLOC(n) malloc(n)
#endif
#ifndef SF_REALLOC
#define SF_REALLOC(p, n) realloc(p, n)
#endif
#ifndef SF_FREE
#define SF_FREE(p) free(p)
#endif
#ifndef SF_ASSERT
#include <assert.h>
#define SF_ASSERT(x) assert(x)
#endif

#if !defined(SF_NO_SIMD) && defined(__AVX512F__)
#define SF__AVX512 1
#include <immintrin.h>
#elif !defined(SF_NO_SIMD) && defined(__AVX2__) && defined(__FMA__)
#define SF__AVX2 1
#include <immintrin.h>
#endif

/* ============================================================================================== */
/* === base: results, allocation, RNG, threads ================================================== */
/* ============================================================================================== */

SFDEF const char *sf_result_name(sf_result r)
{
    switch (r) {
    case SF_OK: return "SF_OK";
    case SF_ERR_INVALID: return "SF_ERR_INVALID";
    case SF_ERR_NOMEM: return "SF_ERR_NOMEM";
    case SF_ERR_IO: return "SF_ERR_IO";
    case SF_ERR_FORMAT: return "SF_ERR_FORMAT";
    case SF_ERR_SHAPE: return "SF_ERR_SHAPE";
    case SF_ERR_RANGE: return "SF_ERR_RANGE";
    case SF_ERR_UNSUPPORTED: return "SF_ERR_UNSUPPORTED";
    }
    return "SF_ERR_UNKNOWN";
}

SFDEF sf_result sf_error(sf_context *ctx, sf_result r, const char *fmt, ...)
{
    if (ctx) {
        va_list ap;
        ctx->result = r;
        va_start(ap, fmt);
        vsnprintf(ctx->message, sizeof ctx->message, fmt, ap);
        va_end(ap);
    }
    return r;
}

SFDEF void sf_clear_error(sf_context *ctx)
{
    ctx->result = SF_OK;
    ctx->message[0] = 0;
}

SFDEF void sf_context_release(sf_context *ctx)
{
    SF_FREE(ctx->scratch);
    ctx->scratch = NULL;
    ctx->scratch_size = 0;
}

/* Overflow-checked size arithmetic: every allocation size computed from outside data goes
   through these, so an absurd count becomes SF_ERR_NOMEM instead of a short buffer. */
static int sf__mul_size(size_t a, size_t b, size_t *out)
{
    if (a != 0 && b > SIZE_MAX / a) return 0;
    *out = a * b;
    return 1;
}
static int sf__add_size(size_t a, size_t b, size_t *out)
{
    if (b > SIZE_MAX - a) return 0;
    *out = a + b;
    return 1;
}

static void *sf__alloc(sf_context *ctx, size_t count, size_t elem)
{
    size_t bytes;
    void *p;
    if (!sf__mul_size(count, elem, &bytes)) {
        sf_error(ctx, SF_ERR_NOMEM, "allocation size overflows (%lu x %lu bytes)",
                 (unsigned long)count, (unsigned long)elem);
        return NULL;
    }
    p = SF_MALLOC(bytes ? bytes : 1);
    if (!p) sf_error(ctx, SF_ERR_NOMEM, "out of memory allocating %lu bytes", (unsigned long)bytes);
    return p;
}
static void *sf__calloc(sf_context *ctx, size_t count, size_t elem)
{
    void *p = sf__alloc(ctx, count, elem);
    if (p) memset(p, 0, count * elem);
    return p;
}
/* Zeroed float buffers on 64-byte boundaries (the heap gives 16): a vector load or store
   then never straddles two cache lines. Measured: Adam over 40M parameters took 29.6 ms on
   calloc's memory and 20 ms on aligned memory. The block's own pointer sits just before. */
static float *sf__floats_alloc(sf_context *ctx, size_t n)
{
    size_t bytes;
    unsigned char *raw, *p;
    if (!sf__mul_size(n ? n : 1, sizeof(float), &bytes) || !sf__add_size(bytes, 64 + sizeof(void *), &bytes)) {
        sf_error(ctx, SF_ERR_NOMEM, "out of memory: %lu floats do not fit a size_t", (unsigned long)n);
        return NULL;
    }
    raw = (unsigned char *)sf__alloc(ctx, bytes, 1);
    if (!raw) return NULL;
    p = raw + sizeof(void *);
    p += (64 - (size_t)((uintptr_t)p & 63)) & 63;
    memcpy(p - sizeof(void *), &raw, sizeof raw);
    memset(p, 0, n * sizeof(float));
    return (float *)p;
}

static void sf__floats_free(float *f)
{
    void *raw;
    if (!f) return;
    memcpy(&raw, (unsigned char *)f - sizeof(void *), sizeof raw);
    SF_FREE(raw);
}

static char *sf__strdup(sf_context *ctx, const char *s)
{
    size_t n = strlen(s) + 1;
    char *d = (char *)sf__alloc(ctx, n, 1);
    if (d) memcpy(d, s, n);
    return d;
}

/* The context's scratch buffer, 64-byte aligned, grown (never shrunk) on demand. */
static float *sf__scratch(sf_context *ctx, size_t floats)
{
    size_t bytes;
    if (!sf__mul_size(floats, sizeof(float), &bytes) || !sf__add_size(bytes, 64, &bytes)) {
        sf_error(ctx, SF_ERR_NOMEM, "scratch size overflows");
        return NULL;
    }
    if (bytes > ctx->scratch_size) {
        void *p;
        SF_FREE(ctx->scratch);
        p = SF_MALLOC(bytes);
        ctx->scratch = p;
        ctx->scratch_size = p ? bytes : 0;
        if (!p) {
            sf_error(ctx, SF_ERR_NOMEM, "out of memory for %lu bytes of scratch", (unsigned long)bytes);
            return NULL;
        }
    }
    return (float *)(((uintptr_t)ctx->scratch + 63) & ~(uintptr_t)63);
}

SFDEF void sf_parallel_run(sf_context *ctx, int n_tasks, sf_task_fn fn, void *arg)
{
    int i;
    if (n_tasks <= 0) return;
    if (ctx && ctx->parallel_for && n_tasks > 1) {
        ctx->parallel_for(ctx->parallel_user, n_tasks, fn, arg);
        return;
    }
    for (i = 0; i < n_tasks; i++) fn(arg, i);
}

/* --- RNG: PCG32 ------------------------------------------------------------------------------ */
SFDEF uint32_t sf_rng_u32(sf_rng *rng)
{
    uint64_t old = rng->state;
    uint32_t xorshifted, rot;
    rng->state = old * 6364136223846793005ULL + rng->inc;
    xorshifted = (uint32_t)(((old >> 18) ^ old) >> 27);
    rot = (uint32_t)(old >> 59);
    return (xorshifted >> rot) | (xorshifted << ((32u - rot) & 31u));
}

static uint64_t sf__mix64(uint64_t x)   /* splitmix64's finalizer: well-mixed seeds from ids */
{
    x += 0x9E3779B97F4A7C15ull;
    x = (x ^ (x >> 30)) * 0xBF58476D1CE4E5B9ull;
    x = (x ^ (x >> 27)) * 0x94D049BB133111EBull;
    return x ^ (x >> 31);
}

SFDEF void sf_rng_seed(sf_rng *rng, uint64_t seed, uint64_t stream)
{
    rng->state = 0;
    rng->inc = (stream << 1) | 1u;
    sf_rng_u32(rng);
    rng->state += seed;
    sf_rng_u32(rng);
}

SFDEF uint32_t sf_rng_below(sf_rng *rng, uint32_t n)
{
    /* rejection of the low tail keeps every residue equally likely */
    uint32_t threshold = (uint32_t)(-n) % n, r;
    do r = sf_rng_u32(rng); while (r < threshold);
    return r % n;
}

SFDEF float sf_rng_uniform(sf_rng *rng) { return (float)(sf_rng_u32(rng) >> 8) * (1.0f / 16777216.0f); }

SFDEF double sf_rng_uniform_double(sf_rng *rng)
{
    uint64_t hi = sf_rng_u32(rng) >> 5, lo = sf_rng_u32(rng) >> 6;
    return (double)(hi * 67108864u + lo) * (1.0 / 9007199254740992.0);
}

SFDEF float sf_rng_normal(sf_rng *rng)
{
    /* Box-Muller with u1 in (0, 1]; one of the pair is dropped so the stream stays stateless. */
    double u1 = 1.0 - sf_rng_uniform_double(rng), u2 = sf_rng_uniform_double(rng);
    return (float)(sqrt(-2.0 * log(u1)) * cos(6.283185307179586 * u2));
}

/* --- threads ---------------------------------------------------------------------------------- */
#ifdef SF_THREADS
#include <pthread.h>
/* All pool state is guarded by the mutex. The waiting sides first spin for a while on atomic
   reads of `generation` / `tasks_done` (hints only, written under the lock), because waking a
   sleeping thread costs tens of microseconds: more than a small matmul. */
#if defined(__GNUC__) || defined(__clang__)
#define SF__ALOAD(p) __atomic_load_n(p, __ATOMIC_ACQUIRE)
#define SF__ASTORE(p, v) __atomic_store_n(p, v, __ATOMIC_RELEASE)
#define SF__POOL_SPIN 20000
#if defined(__x86_64__) || defined(__i386__)
#define SF__PAUSE() __builtin_ia32_pause()
#else
#define SF__PAUSE() ((void)0)
#endif
#else
#define SF__ALOAD(p) (*(p))
#define SF__ASTORE(p, v) (*(p) = (v))
#define SF__POOL_SPIN 0
#define SF__PAUSE() ((void)0)
#endif

struct sf_thread_pool {
    int n_threads;             /* including the caller */
    pthread_t *workers;
    pthread_mutex_t lock;
    pthread_cond_t work_ready, work_done;
    sf_task_fn fn;
    void *arg;
    int n_tasks, next_task, tasks_done;
    unsigned generation;
    int quit, sleepers, caller_waiting;
};

/* Takes tasks until none is left; called with the lock held, returns with it held. */
static void sf__pool_drain(sf_thread_pool *p)
{
    while (p->next_task < p->n_tasks) {
        int task = p->next_task++;
        sf_task_fn fn = p->fn;
        void *arg = p->arg;
        pthread_mutex_unlock(&p->lock);
        fn(arg, task);
        pthread_mutex_lock(&p->lock);
        SF__ASTORE(&p->tasks_done, p->tasks_done + 1);
        if (p->tasks_done == p->n_tasks && p->caller_waiting) pthread_cond_signal(&p->work_done);
    }
}

static void *sf__pool_worker(void *user)
{
    sf_thread_pool *p = (sf_thread_pool *)user;
    unsigned seen = 0;
    int spin;
    pthread_mutex_lock(&p->lock);
    for (;;) {
        while (!p->quit && p->generation == seen) {
            pthread_mutex_unlock(&p->lock);
            for (spin = 0; spin < SF__POOL_SPIN && SF__ALOAD(&p->generation) == seen && !SF__ALOAD(&p->quit); spin++) SF__PAUSE();
            pthread_mutex_lock(&p->lock);
            if (p->quit || p->generation != seen) break;
            p->sleepers++;
            pthread_cond_wait(&p->work_ready, &p->lock);
            p->sleepers--;
        }
        if (p->quit) break;
        seen = p->generation;
        sf__pool_drain(p);
    }
    pthread_mutex_unlock(&p->lock);
    return NULL;
}

SFDEF sf_thread_pool *sf_thread_pool_create(int n_threads)
{
    sf_thread_pool *p;
    int i;
    if (n_threads < 1) n_threads = 1;
    p = (sf_thread_pool *)SF_MALLOC(sizeof *p);
    if (!p) return NULL;
    memset(p, 0, sizeof *p);
    p->n_threads = n_threads;
    pthread_mutex_init(&p->lock, NULL);
    pthread_cond_init(&p->work_ready, NULL);
    pthread_cond_init(&p->work_done, NULL);
    if (n_threads > 1) {
        p->workers = (pthread_t *)SF_MALLOC(sizeof(pthread_t) * (size_t)(n_threads - 1));
        if (!p->workers) { p->n_threads = 1; return p; }
        for (i = 0; i < n_threads - 1; i++)
            if (pthread_create(&p->workers[i], NULL, sf__pool_worker, p) != 0) break;
        p->n_threads = i + 1; /* fewer workers if the system refused some */
    }
    return p;
}

SFDEF void sf_thread_pool_destroy(sf_thread_pool *p)
{
    int i;
    if (!p) return;
    pthread_mutex_lock(&p->lock);
    SF__ASTORE(&p->quit, 1);
    pthread_cond_broadcast(&p->work_ready);
    pthread_mutex_unlock(&p->lock);
    for (i = 0; i < p->n_threads - 1; i++) pthread_join(p->workers[i], NULL);
    pthread_mutex_destroy(&p->lock);
    pthread_cond_destroy(&p->work_ready);
    pthread_cond_destroy(&p->work_done);
    SF_FREE(p->workers);
    SF_FREE(p);
}

SFDEF int sf_thread_pool_size(const sf_thread_pool *p) { return p ? p->n_threads : 1; }

SFDEF void sf_thread_pool_parallel_for(void *user, int n_tasks, sf_task_fn fn, void *arg)
{
    sf_thread_pool *p = (sf_thread_pool *)user;
    int i, spin;
    if (!p || p->n_threads <= 1 || n_tasks <= 1) {
        for (i = 0; i < n_tasks; i++) fn(arg, i);
        return;
    }
    pthread_mutex_lock(&p->lock);
    p->fn = fn;
    p->arg = arg;
    p->n_tasks = n_tasks;
    p->next_task = 0;
    SF__ASTORE(&p->tasks_done, 0);
    SF__ASTORE(&p->generation, p->generation + 1);
    if (p->sleepers) pthread_cond_broadcast(&p->work_ready);
    sf__pool_drain(p);
    while (p->tasks_done < p->n_tasks) {
        pthread_mutex_unlock(&p->lock);
        for (spin = 0; spin < SF__POOL_SPIN && SF__ALOAD(&p->tasks_done) < n_tasks; spin++) SF__PAUSE();
        pthread_mutex_lock(&p->lock);
        if (p->tasks_done >= p->n_tasks) break;
        p->caller_waiting = 1;
        pthread_cond_wait(&p->work_done, &p->lock);
        p->caller_waiting = 0;
    }
    p->n_tasks = 0;
    pthread_mutex_unlock(&p->lock);
}

SFDEF void sf_context_set_thread_pool(sf_context *ctx, sf_thread_pool *pool)
{
    ctx->parallel_for = pool ? sf_thread_pool_parallel_for : NULL;
    ctx->parallel_user = pool;
}
#endif /* SF_THREADS */

/* ============================================================================================== */
/* === tensor & autograd ======================================================================== */
/* ============================================================================================== */

static size_t sf__shape_size(int ndim, const int *shape)
{
    size_t n = 1;
    int i;
    for (i = 0; i < ndim; i++) n *= (size_t)shape[i];
    return n;
}

/* Validates a shape given by a caller: rank, non-negative dims, no size overflow. */
static sf_result sf__check_shape(sf_context *ctx, const char *who, int ndim, const int *shape)
{
    size_t n = 1;
    int i;
    if (ndim < 0 || ndim > SF_MAX_DIMS)
        return sf_error(ctx, SF_ERR_SHAPE, "%s: %d dimensions (at most %d)", who, ndim, SF_MAX_DIMS);
    if (ndim > 0 && !shape) return sf_error(ctx, SF_ERR_INVALID, "%s: shape is NULL", who);
    for (i = 0; i < ndim; i++) {
        if (shape[i] < 0) return sf_error(ctx, SF_ERR_SHAPE, "%s: dimension %d is negative (%d)", who, i, shape[i]);
        if (!sf__mul_size(n, (size_t)shape[i], &n) || n > SIZE_MAX / 8)
            return sf_error(ctx, SF_ERR_NOMEM, "%s: shape is too large", who);
    }
    return SF_OK;
}

SFDEF const char *sf_tensor_shape_str(const sf_tensor *t, char *buf, size_t cap)
{
    size_t len = 0;
    int i;
    if (!cap) return buf;
    buf[0] = 0;
    len += (size_t)snprintf(buf + len, cap - len, "(");
    for (i = 0; t && i < t->ndim && len < cap; i++)
        len += (size_t)snprintf(buf + len, cap - len, i ? ", %d" : "%d", t->shape[i]);
    if (len < cap) snprintf(buf + len, cap - len, ")");
    return buf;
}

SFDEF sf_tensor *sf_tensor_create(sf_context *ctx, int ndim, const int *shape, int requires_grad)
{
    sf_tensor *t;
    size_t n;
    if (sf__check_shape(ctx, "sf_tensor_create", ndim, shape) != SF_OK) return NULL;
    n = sf__shape_size(ndim, shape);
    t = (sf_tensor *)sf__calloc(ctx, 1, sizeof *t);
    if (!t) return NULL;
    t->ndim = ndim;
    if (ndim) memcpy(t->shape, shape, sizeof(int) * (size_t)ndim);
    t->size = n;
    t->owned = 1;
    t->requires_grad = requires_grad != 0;
    t->data = sf__floats_alloc(ctx, n);
    if (t->data && requires_grad) t->grad = sf__floats_alloc(ctx, n);
    if (!t->data || (requires_grad && !t->grad)) {
        sf_tensor_destroy(t);
        return NULL;
    }
    return t;
}

SFDEF void sf_tensor_destroy(sf_tensor *t)
{
    if (!t || !t->owned) return;
    sf__floats_free(t->data);
    sf__floats_free(t->grad);
    sf__floats_free(t->grad_spare);
    SF_FREE(t);
}

SFDEF void sf_tensor_fill(sf_tensor *t, float value)
{
    size_t i;
    for (i = 0; i < t->size; i++) t->data[i] = value;
}

SFDEF void sf_tensor_zero_grad(sf_tensor *t)
{
    if (t && !t->grad && t->grad_spare) { t->grad = t->grad_spare; t->grad_spare = NULL; }
    if (t && t->grad) memset(t->grad, 0, t->size * sizeof(float));
}

SFDEF int sf_tensor_same_shape(const sf_tensor *a, const sf_tensor *b)
{
    int i;
    if (a->ndim != b->ndim) return 0;
    for (i = 0; i < a->ndim; i++)
        if (a->shape[i] != b->shape[i]) return 0;
    return 1;
}

/* --- arena ------------------------------------------------------------------------------------ */
typedef struct sf__arena_block {
    struct sf__arena_block *next;
    size_t size, used;
    unsigned char *base;        /* 64-byte aligned start */
} sf__arena_block;

#define SF__ARENA_MIN_BLOCK ((size_t)1 << 20)

static sf__arena_block *sf__arena_block_new(size_t size)
{
    size_t total;
    sf__arena_block *b;
    if (!sf__add_size(size, sizeof(sf__arena_block) + 64, &total)) return NULL;
    b = (sf__arena_block *)SF_MALLOC(total);
    if (!b) return NULL;
    b->next = NULL;
    b->size = size;
    b->used = 0;
    b->base = (unsigned char *)(((uintptr_t)(b + 1) + 63) & ~(uintptr_t)63);
    return b;
}

SFDEF void *sf_arena_alloc(sf_arena *a, size_t bytes)
{
    sf__arena_block *b = a->blocks;
    size_t need;
    if (!sf__add_size(bytes, 63, &need)) return NULL;
    need &= ~(size_t)63;
    if (!b || b->size - b->used < need) {
        size_t size = b ? b->size * 2 : SF__ARENA_MIN_BLOCK;
        if (size < need) size = need;
        b = sf__arena_block_new(size);
        if (!b) return NULL;
        b->next = a->blocks;
        a->blocks = b;
    }
    b->used += need;
    a->used += need;
    if (a->used > a->peak) a->peak = a->used;
    return b->base + b->used - need;
}

SFDEF void sf_arena_reset(sf_arena *a)
{
    sf__arena_block *b = a->blocks;
    if (b && b->next) {
        /* several blocks: replace them by one that holds everything, so the next step runs
           without allocating (and touches the same pages again) */
        size_t total = 0;
        while (b) {
            sf__arena_block *next = b->next;
            total += b->size;
            SF_FREE(b);
            b = next;
        }
        a->blocks = sf__arena_block_new(total); /* NULL is fine: allocation retries later */
    } else if (b) {
        b->used = 0;
    }
    a->used = 0;
}

SFDEF void sf_arena_release(sf_arena *a)
{
    sf__arena_block *b = a->blocks;
    while (b) {
        sf__arena_block *next = b->next;
        SF_FREE(b);
        b = next;
    }
    a->blocks = NULL;
    a->used = a->peak = 0;
}

/* --- tape ------------------------------------------------------------------------------------- */
typedef struct sf__node sf__node;
typedef void (*sf__backward_fn)(sf_tape *t, sf__node *n);
struct sf__node {
    sf__node *prev;
    sf__backward_fn backward;
    sf_tensor *out;
    sf_tensor *in[3];
    float f[2];        /* op parameters (slope, temperature, ...) */
    int i[4];          /* op parameters (axis, flags, counts) */
    void *aux;         /* saved data (indices, argmax, norms, input lists) */
};

SFDEF void sf_tape_init(sf_tape *t, sf_context *ctx)
{
    memset(t, 0, sizeof *t);
    t->ctx = ctx;
}

SFDEF void sf_tape_reset(sf_tape *t)
{
    sf_arena_reset(&t->arena);
    t->last = NULL;
    t->n_nodes = 0;
    t->error = SF_OK;
}

SFDEF void sf_tape_release(sf_tape *t)
{
    sf_arena_release(&t->arena);
    t->last = NULL;
    t->n_nodes = 0;
}

/* Records the first error of the tape (the context keeps the message). */
static void *sf__fail(sf_tape *t, sf_result r, const char *fmt, ...)
{
    if (t->error == SF_OK) {
        va_list ap;
        t->error = r;
        t->ctx->result = r;
        va_start(ap, fmt);
        vsnprintf(t->ctx->message, sizeof t->ctx->message, fmt, ap);
        va_end(ap);
    }
    return NULL;
}

static void *sf__talloc(sf_tape *t, size_t count, size_t elem)
{
    size_t bytes;
    void *p = NULL;
    if (sf__mul_size(count, elem, &bytes)) p = sf_arena_alloc(&t->arena, bytes);
    if (!p) sf__fail(t, SF_ERR_NOMEM, "tape arena: out of memory for %lu x %lu bytes",
                     (unsigned long)count, (unsigned long)elem);
    return p;
}

static sf_tensor *sf__new(sf_tape *t, int ndim, const int *shape)
{
    sf_tensor *x;
    size_t n;
    if (sf__check_shape(t->ctx, "tensor", ndim, shape) != SF_OK)
        return (sf_tensor *)sf__fail(t, t->ctx->result, "%s", t->ctx->message);
    n = sf__shape_size(ndim, shape);
    x = (sf_tensor *)sf__talloc(t, 1, sizeof *x);
    if (!x) return NULL;
    memset(x, 0, sizeof *x);
    x->data = (float *)sf__talloc(t, n ? n : 1, sizeof(float));
    if (!x->data) return NULL;
    x->ndim = ndim;
    if (ndim) memcpy(x->shape, shape, sizeof(int) * (size_t)ndim);
    x->size = n;
    return x;
}

static sf_tensor *sf__new_like(sf_tape *t, const sf_tensor *x) { return sf__new(t, x->ndim, x->shape); }

SFDEF sf_tensor *sf_tape_tensor(sf_tape *t, int ndim, const int *shape) { return sf__new(t, ndim, shape); }

SFDEF sf_tensor *sf_tape_zeros(sf_tape *t, int ndim, const int *shape)
{
    sf_tensor *x = sf__new(t, ndim, shape);
    if (x) memset(x->data, 0, x->size * sizeof(float));
    return x;
}

SFDEF sf_tensor *sf_tape_from(sf_tape *t, int ndim, const int *shape, const float *data)
{
    sf_tensor *x = sf__new(t, ndim, shape);
    if (x && data) memcpy(x->data, data, x->size * sizeof(float));
    return x;
}

SFDEF int32_t *sf_tape_ints(sf_tape *t, size_t count)
{
    return (int32_t *)sf__talloc(t, count ? count : 1, sizeof(int32_t));
}

/* Adds a node for out when an input needs a gradient; returns it (NULL: nothing recorded, or
   an allocation failure, which sets the tape's error). */
static sf__node *sf__record(sf_tape *t, sf_tensor *out, sf__backward_fn bw, sf_tensor *a,
                            sf_tensor *b, sf_tensor *c)
{
    sf__node *n;
    int need = (a && a->requires_grad) || (b && b->requires_grad) || (c && c->requires_grad);
    if (t->no_grad || !need) return NULL;
    n = (sf__node *)sf__talloc(t, 1, sizeof *n);
    if (!n) return NULL;
    memset(n, 0, sizeof *n);
    n->prev = t->last;
    n->backward = bw;
    n->out = out;
    n->in[0] = a;
    n->in[1] = b;
    n->in[2] = c;
    out->requires_grad = 1;
    t->last = n;
    t->n_nodes++;
    return n;
}

/* Gradient buffer of x during backward (NULL when x needs none). *fresh = 1 when it is new
   (from the tape, or a cleared parameter's spare) and holds garbage: the caller then writes
   every element instead of adding. */
static float *sf__grad_w(sf_tape *t, sf_tensor *x, int *fresh)
{
    *fresh = 0;
    if (!x || !x->requires_grad) return NULL;
    if (!x->grad) {
        if (x->grad_spare) { x->grad = x->grad_spare; x->grad_spare = NULL; }
        else x->grad = (float *)sf__talloc(t, x->size ? x->size : 1, sizeof(float));
        *fresh = x->grad != NULL;
    }
    return x->grad;
}

/* The same, zeroed on first use: for ops that add into it. */
static float *sf__grad(sf_tape *t, sf_tensor *x)
{
    int fresh;
    float *g = sf__grad_w(t, x, &fresh);
    if (fresh) memset(g, 0, x->size * sizeof(float));
    return g;
}

SFDEF sf_result sf_backward_from(sf_tape *t, sf_tensor *y, const float *dy)
{
    sf__node *n;
    float *g;
    size_t i;
    int fresh;
    if (t->error != SF_OK) return t->error;
    if (!y) return sf_error(t->ctx, SF_ERR_INVALID, "sf_backward: the output is NULL (an earlier op failed?)");
    if (!y->requires_grad)
        return sf_error(t->ctx, SF_ERR_INVALID, "sf_backward: the output does not depend on anything that requires grad");
    g = sf__grad_w(t, y, &fresh);   /* a fresh buffer is written, not zeroed and added to */
    if (!g) return t->error;
    if (fresh) for (i = 0; i < y->size; i++) g[i] = dy ? dy[i] : 1.0f;
    else for (i = 0; i < y->size; i++) g[i] += dy ? dy[i] : 1.0f;
    for (n = t->last; n && t->error == SF_OK; n = n->prev)
        if (n->out->grad) n->backward(t, n);
    return t->error;
}

SFDEF sf_result sf_backward(sf_tape *t, sf_tensor *loss)
{
    if (loss && loss->size != 1) {
        char s[64];
        return sf_error(t->ctx, SF_ERR_SHAPE, "sf_backward: the loss must have one element, not %s",
                        sf_tensor_shape_str(loss, s, sizeof s));
    }
    return sf_backward_from(t, loss, NULL);
}

/* --- elementwise arithmetic ------------------------------------------------------------------- */
/* A broadcast pairing of a (na values) and b (nb values) over an output of n values: the output
   is `outer` blocks of `inner` values; operand x reads block o, element j at
   o * block_x + j * elem_x (strides 0 where it repeats). */
typedef struct sf__bcast { size_t outer, inner, block_a, elem_a, block_b, elem_b; } sf__bcast;

static int sf__is_trailing(const sf_tensor *small, const sf_tensor *big)
{
    int i, lead = 0;
    while (lead < small->ndim && small->shape[lead] == 1) lead++;
    if (small->ndim - lead > big->ndim) return 0;
    for (i = lead; i < small->ndim; i++)
        if (small->shape[i] != big->shape[big->ndim - small->ndim + i]) return 0;
    return 1;
}

static sf__bcast sf__bcast_make(size_t na, size_t nb)
{
    sf__bcast c;
    size_t n = na > nb ? na : nb, small = na < nb ? na : nb;
    if (small == 1 || na == nb) {
        c.outer = 1; c.inner = n;
        c.block_a = c.block_b = 0;
        c.elem_a = na == 1 && n != 1 ? 0 : 1;
        c.elem_b = nb == 1 && n != 1 ? 0 : 1;
    } else {
        c.outer = small ? n / small : 0; c.inner = small;
        c.block_a = na == n ? small : 0; c.elem_a = 1;
        c.block_b = nb == n ? small : 0; c.elem_b = 1;
    }
    return c;
}

enum { SF__ADD, SF__SUB, SF__MUL, SF__DIV };

static void sf__binary_backward(sf_tape *t, sf__node *nd)
{
    sf_tensor *a = nd->in[0], *b = nd->in[1], *y = nd->out;
    float *ga = sf__grad(t, a), *gb = sf__grad(t, b);
    const float *dy = y->grad;
    sf__bcast c = sf__bcast_make(a->size, b->size);
    int op = nd->i[0];
    size_t o, j;
    for (o = 0; o < c.outer; o++) {
        const float *pa = a->data + o * c.block_a, *pb = b->data + o * c.block_b, *py = dy + o * c.inner;
        float *qa = ga ? ga + o * c.block_a : NULL, *qb = gb ? gb + o * c.block_b : NULL;
        for (j = 0; j < c.inner; j++) {
            float av = pa[j * c.elem_a], bv = pb[j * c.elem_b], g = py[j];
            float da, db;
            switch (op) {
            case SF__ADD: da = g; db = g; break;
            case SF__SUB: da = g; db = -g; break;
            case SF__MUL: da = g * bv; db = g * av; break;
            default: da = g / bv; db = -g * av / (bv * bv); break;
            }
            if (qa) qa[j * c.elem_a] += da;
            if (qb) qb[j * c.elem_b] += db;
        }
    }
}

static sf_tensor *sf__binary(sf_tape *t, sf_tensor *a, sf_tensor *b, int op, const char *who)
{
    sf_tensor *big, *y;
    sf__node *nd;
    sf__bcast c;
    size_t o, j;
    if (!a || !b) return NULL;
    big = a->size >= b->size ? a : b;
    if (!sf__is_trailing(big == a ? b : a, big)) {
        char sa[64], sb[64];
        return (sf_tensor *)sf__fail(t, SF_ERR_SHAPE, "%s: shapes %s and %s do not broadcast", who,
                                     sf_tensor_shape_str(a, sa, sizeof sa), sf_tensor_shape_str(b, sb, sizeof sb));
    }
    y = sf__new_like(t, big);
    if (!y) return NULL;
    c = sf__bcast_make(a->size, b->size);
    for (o = 0; o < c.outer; o++) {
        const float *pa = a->data + o * c.block_a, *pb = b->data + o * c.block_b;
        float *py = y->data + o * c.inner;
        switch (op) {
        case SF__ADD: for (j = 0; j < c.inner; j++) py[j] = pa[j * c.elem_a] + pb[j * c.elem_b]; break;
        case SF__SUB: for (j = 0; j < c.inner; j++) py[j] = pa[j * c.elem_a] - pb[j * c.elem_b]; break;
        case SF__MUL: for (j = 0; j < c.inner; j++) py[j] = pa[j * c.elem_a] * pb[j * c.elem_b]; break;
        default: for (j = 0; j < c.inner; j++) py[j] = pa[j * c.elem_a] / pb[j * c.elem_b]; break;
        }
    }
    nd = sf__record(t, y, sf__binary_backward, a, b, NULL);
    if (nd) nd->i[0] = op;
    return t->error ? NULL : y;
}

SFDEF sf_tensor *sf_add(sf_tape *t, sf_tensor *a, sf_tensor *b) { return sf__binary(t, a, b, SF__ADD, "sf_add"); }
SFDEF sf_tensor *sf_sub(sf_tape *t, sf_tensor *a, sf_tensor *b) { return sf__binary(t, a, b, SF__SUB, "sf_sub"); }
SFDEF sf_tensor *sf_mul(sf_tape *t, sf_tensor *a, sf_tensor *b) { return sf__binary(t, a, b, SF__MUL, "sf_mul"); }
SFDEF sf_tensor *sf_div(sf_tape *t, sf_tensor *a, sf_tensor *b) { return sf__binary(t, a, b, SF__DIV, "sf_div"); }

/* --- unary elementwise (also the activations of the layers section) --------------------------- */
enum { SF__SCALE, SF__RELU, SF__LEAKY, SF__ELU, SF__TANH, SF__SIGMOID, SF__EXP, SF__LOG, SF__SQRT, SF__SQUARE };

static float sf__sigmoidf(float x)
{
    if (x >= 0) return 1.0f / (1.0f + expf(-x));
    else { float e = expf(x); return e / (1.0f + e); }
}

/* Elementwise work in chunks through the context (large tensors only): each element's
   arithmetic is the same in any chunk, so the split never changes a bit. */
typedef struct sf__ew_job {
    int op, backward, n_tasks;
    float p;
    const float *xv, *yv, *dy;
    float *out;
    size_t n;
} sf__ew_job;

static int sf__ew_tasks(const sf_context *ctx, size_t n)
{
    return ctx->parallel_for && n >= ((size_t)1 << 16) ? 16 : 1;
}

static void sf__unary_task(void *arg, int task)
{
    const sf__ew_job *J = (const sf__ew_job *)arg;
    const float *xv = J->xv, *yv = J->yv, *dy = J->dy;
    float p = J->p, *o = J->out;
    size_t i = J->n * (size_t)task / (size_t)J->n_tasks, n = J->n * (size_t)(task + 1) / (size_t)J->n_tasks;
    if (J->backward) {
        switch (J->op) {
        case SF__SCALE: for (; i < n; i++) o[i] += dy[i] * p; break;
        case SF__RELU: for (; i < n; i++) o[i] += xv[i] > 0 ? dy[i] : 0.0f; break;
        case SF__LEAKY: for (; i < n; i++) o[i] += xv[i] > 0 ? dy[i] : dy[i] * p; break;
        case SF__ELU: for (; i < n; i++) o[i] += xv[i] > 0 ? dy[i] : dy[i] * (yv[i] + p); break;
        case SF__TANH: for (; i < n; i++) o[i] += dy[i] * (1.0f - yv[i] * yv[i]); break;
        case SF__SIGMOID: for (; i < n; i++) o[i] += dy[i] * yv[i] * (1.0f - yv[i]); break;
        case SF__EXP: for (; i < n; i++) o[i] += dy[i] * yv[i]; break;
        case SF__LOG: for (; i < n; i++) o[i] += dy[i] / xv[i]; break;
        case SF__SQRT: for (; i < n; i++) o[i] += dy[i] * 0.5f / yv[i]; break;
        default: for (; i < n; i++) o[i] += dy[i] * 2.0f * xv[i]; break;
        }
        return;
    }
    switch (J->op) {
    case SF__SCALE: for (; i < n; i++) o[i] = xv[i] * p; break;
    case SF__RELU: for (; i < n; i++) o[i] = xv[i] > 0 ? xv[i] : 0.0f; break;
    case SF__LEAKY: for (; i < n; i++) o[i] = xv[i] > 0 ? xv[i] : xv[i] * p; break;
    case SF__ELU: for (; i < n; i++) o[i] = xv[i] > 0 ? xv[i] : p * expm1f(xv[i]); break;
    case SF__TANH: for (; i < n; i++) o[i] = tanhf(xv[i]); break;
    case SF__SIGMOID: for (; i < n; i++) o[i] = sf__sigmoidf(xv[i]); break;
    case SF__EXP: for (; i < n; i++) o[i] = expf(xv[i]); break;
    case SF__LOG: for (; i < n; i++) o[i] = logf(xv[i]); break;
    case SF__SQRT: for (; i < n; i++) o[i] = sqrtf(xv[i]); break;
    default: for (; i < n; i++) o[i] = xv[i] * xv[i]; break;
    }
}

static void sf__unary_backward(sf_tape *t, sf__node *nd)
{
    sf_tensor *x = nd->in[0], *y = nd->out;
    sf__ew_job J;
    memset(&J, 0, sizeof J);
    J.out = sf__grad(t, x);
    if (!J.out) return;
    J.op = nd->i[0]; J.p = nd->f[0]; J.backward = 1;
    J.xv = x->data; J.yv = y->data; J.dy = y->grad; J.n = x->size;
    J.n_tasks = sf__ew_tasks(t->ctx, J.n);
    sf_parallel_run(t->ctx, J.n_tasks, sf__unary_task, &J);
}

static sf_tensor *sf__unary(sf_tape *t, sf_tensor *x, int op, float p)
{
    sf_tensor *y;
    sf__node *nd;
    sf__ew_job J;
    if (!x) return NULL;
    y = sf__new_like(t, x);
    if (!y) return NULL;
    memset(&J, 0, sizeof J);
    J.op = op; J.p = p; J.xv = x->data; J.out = y->data; J.n = x->size;
    J.n_tasks = sf__ew_tasks(t->ctx, J.n);
    sf_parallel_run(t->ctx, J.n_tasks, sf__unary_task, &J);
    nd = sf__record(t, y, sf__unary_backward, x, NULL, NULL);
    if (nd) { nd->i[0] = op; nd->f[0] = p; }
    return t->error ? NULL : y;
}

SFDEF sf_tensor *sf_scale(sf_tape *t, sf_tensor *x, float s) { return sf__unary(t, x, SF__SCALE, s); }

/* --- vector kernels --------------------------------------------------------------------------- */
/* y += a x and the dot product, explicitly vectorized: compilers at -O2 often leave such loops
   scalar (unknown lengths, possible aliasing). The scalar path sums in another order, so
   results agree within float rounding. */
static void sf__axpy(float *y, float a, const float *x, int n)
{
    int k = 0;
#if SF__AVX512
    __m512 va = _mm512_set1_ps(a);
    for (; k + 16 <= n; k += 16) _mm512_storeu_ps(y + k, _mm512_fmadd_ps(va, _mm512_loadu_ps(x + k), _mm512_loadu_ps(y + k)));
    if (k < n) {
        __mmask16 mk = (__mmask16)((1u << (n - k)) - 1);
        _mm512_mask_storeu_ps(y + k, mk, _mm512_fmadd_ps(va, _mm512_maskz_loadu_ps(mk, x + k), _mm512_maskz_loadu_ps(mk, y + k)));
    }
    return;
#elif SF__AVX2
    __m256 va = _mm256_set1_ps(a);
    for (; k + 8 <= n; k += 8) _mm256_storeu_ps(y + k, _mm256_fmadd_ps(va, _mm256_loadu_ps(x + k), _mm256_loadu_ps(y + k)));
#endif
    for (; k < n; k++) y[k] += a * x[k];
}

/* acc (n) += the sum of the rows of x (rows, n), row by row in order: a bias gradient (the
   scalar double loop stayed scalar at -O2: 0.7 ms over FeaStConv's 13k x 128 output) */
static void sf__add_row_sums(float *acc, const float *x, int rows, int n)
{
    int i;
    for (i = 0; i < rows; i++) sf__axpy(acc, 1.0f, x + (size_t)i * n, n);
}

/* y += a[0] x0 + a[1] x1 + a[2] x2 + a[3] x3 in one pass: bit for bit four sf__axpy calls
   in that order, with y read and written once instead of four times (a thin product's row of
   C then stays in cache instead of being streamed per row of B). */
static void sf__axpy4(float *y, const float *a, const float *x0, const float *x1, const float *x2, const float *x3, int n)
{
    int k = 0;
#if SF__AVX512
    __m512 v0 = _mm512_set1_ps(a[0]), v1 = _mm512_set1_ps(a[1]), v2 = _mm512_set1_ps(a[2]), v3 = _mm512_set1_ps(a[3]);
    for (; k + 16 <= n; k += 16) {
        __m512 acc = _mm512_loadu_ps(y + k);
        acc = _mm512_fmadd_ps(v0, _mm512_loadu_ps(x0 + k), acc);
        acc = _mm512_fmadd_ps(v1, _mm512_loadu_ps(x1 + k), acc);
        acc = _mm512_fmadd_ps(v2, _mm512_loadu_ps(x2 + k), acc);
        acc = _mm512_fmadd_ps(v3, _mm512_loadu_ps(x3 + k), acc);
        _mm512_storeu_ps(y + k, acc);
    }
    if (k < n) {
        __mmask16 mk = (__mmask16)((1u << (n - k)) - 1);
        __m512 acc = _mm512_maskz_loadu_ps(mk, y + k);
        acc = _mm512_fmadd_ps(v0, _mm512_maskz_loadu_ps(mk, x0 + k), acc);
        acc = _mm512_fmadd_ps(v1, _mm512_maskz_loadu_ps(mk, x1 + k), acc);
        acc = _mm512_fmadd_ps(v2, _mm512_maskz_loadu_ps(mk, x2 + k), acc);
        acc = _mm512_fmadd_ps(v3, _mm512_maskz_loadu_ps(mk, x3 + k), acc);
        _mm512_mask_storeu_ps(y + k, mk, acc);
    }
    return;
#elif SF__AVX2
    __m256 v0 = _mm256_set1_ps(a[0]), v1 = _mm256_set1_ps(a[1]), v2 = _mm256_set1_ps(a[2]), v3 = _mm256_set1_ps(a[3]);
    for (; k + 8 <= n; k += 8) {
        __m256 acc = _mm256_loadu_ps(y + k);
        acc = _mm256_fmadd_ps(v0, _mm256_loadu_ps(x0 + k), acc);
        acc = _mm256_fmadd_ps(v1, _mm256_loadu_ps(x1 + k), acc);
        acc = _mm256_fmadd_ps(v2, _mm256_loadu_ps(x2 + k), acc);
        acc = _mm256_fmadd_ps(v3, _mm256_loadu_ps(x3 + k), acc);
        _mm256_storeu_ps(y + k, acc);
    }
#endif
    for (; k < n; k++) {
        float v = y[k];
        v += a[0] * x0[k];
        v += a[1] * x1[k];
        v += a[2] * x2[k];
        v += a[3] * x3[k];
        y[k] = v;
    }
}

#if SF__AVX512
/* Keeps a loaded vector in a register: GCC otherwise folds a load used by several FMAs into
   each of them as a memory operand, and a kernel that loads more often than it multiplies
   stalls on the load ports. An empty asm the compiler cannot see through; elsewhere a no-op. */
#if defined(__GNUC__) || defined(__clang__)
#define SF__KEEP(v) __asm__("" : "+v"(v))
#define SF__NOINLINE __attribute__((noinline))
#else
#define SF__KEEP(v) ((void)0)
#define SF__NOINLINE
#endif
/* A horizontal sum in four shuffles; the _mask_ forms with a defined source because the plain
   ones (and _mm512_reduce_add_ps) trip GCC 12's -Wmaybe-uninitialized. */
static float sf__hsum512(__m512 acc)
{
    const __mmask16 all = (__mmask16)0xFFFF;
    __m512 t = _mm512_add_ps(acc, _mm512_mask_shuffle_f32x4(acc, all, acc, acc, _MM_SHUFFLE(1, 0, 3, 2)));
    t = _mm512_add_ps(t, _mm512_mask_shuffle_f32x4(t, all, t, t, _MM_SHUFFLE(2, 3, 0, 1)));
    t = _mm512_add_ps(t, _mm512_mask_permute_ps(t, all, t, _MM_SHUFFLE(1, 0, 3, 2)));
    t = _mm512_add_ps(t, _mm512_mask_permute_ps(t, all, t, _MM_SHUFFLE(2, 3, 0, 1)));
    return _mm512_cvtss_f32(t);
}
#endif

static float sf__dot(const float *a, const float *b, int n)
{
    int k = 0;
#if SF__AVX512
    __m512 acc = _mm512_setzero_ps();
    for (; k + 16 <= n; k += 16) acc = _mm512_fmadd_ps(_mm512_loadu_ps(a + k), _mm512_loadu_ps(b + k), acc);
    if (k < n) {
        __mmask16 mk = (__mmask16)((1u << (n - k)) - 1);
        acc = _mm512_fmadd_ps(_mm512_maskz_loadu_ps(mk, a + k), _mm512_maskz_loadu_ps(mk, b + k), acc);
    }
    return sf__hsum512(acc);
#else
    float s = 0;
#if SF__AVX2
    __m256 acc = _mm256_setzero_ps();
    float lanes[8];
    int l;
    for (; k + 8 <= n; k += 8) acc = _mm256_fmadd_ps(_mm256_loadu_ps(a + k), _mm256_loadu_ps(b + k), acc);
    _mm256_storeu_ps(lanes, acc);
    for (l = 0; l < 8; l++) s += lanes[l];
#endif
    for (; k < n; k++) s += a[k] * b[k];
    return s;
#endif
}

/* The sum of n floats in 16 lanes (eight on AVX2), then across them. */
static float sf__sum(const float *a, size_t n)
{
    size_t k = 0;
    float s = 0;
#if SF__AVX512
    __m512 acc = _mm512_setzero_ps();
    for (; k + 16 <= n; k += 16) acc = _mm512_add_ps(acc, _mm512_loadu_ps(a + k));
    s = sf__hsum512(acc);
#elif SF__AVX2
    __m256 acc = _mm256_setzero_ps();
    float lanes[8];
    int l;
    for (; k + 8 <= n; k += 8) acc = _mm256_add_ps(acc, _mm256_loadu_ps(a + k));
    _mm256_storeu_ps(lanes, acc);
    for (l = 0; l < 8; l++) s += lanes[l];
#endif
    for (; k < n; k++) s += a[k];
    return s;
}

/* out[i] = sf__dot(a[i], b, n) for i < m <= 8, bit for bit, in one pass over b: the
   independent sums hide the FMA latency that chains a single dot, and b (a row of W in a thin
   product) is read once for all m. Named accumulators: an array would live on the stack. */
static void sf__dotn(const float *const *a, int m, const float *b, int n, float *out)
{
#if SF__AVX512
    if (m > 1) {
        const float *a0 = a[0], *a1 = a[m > 1], *a2 = a[m > 2 ? 2 : 0], *a3 = a[m > 3 ? 3 : 0], *a4 = a[m > 4 ? 4 : 0],
                    *a5 = a[m > 5 ? 5 : 0], *a6 = a[m > 6 ? 6 : 0], *a7 = a[m > 7 ? 7 : 0];
        __m512 s0 = _mm512_setzero_ps(), s1 = s0, s2 = s0, s3 = s0, s4 = s0, s5 = s0, s6 = s0, s7 = s0;
        float r[8];
        int k = 0, i;
        if (m > 4) {
            for (; k + 16 <= n; k += 16) {
                __m512 bv = _mm512_loadu_ps(b + k);
                s0 = _mm512_fmadd_ps(_mm512_loadu_ps(a0 + k), bv, s0); s1 = _mm512_fmadd_ps(_mm512_loadu_ps(a1 + k), bv, s1);
                s2 = _mm512_fmadd_ps(_mm512_loadu_ps(a2 + k), bv, s2); s3 = _mm512_fmadd_ps(_mm512_loadu_ps(a3 + k), bv, s3);
                s4 = _mm512_fmadd_ps(_mm512_loadu_ps(a4 + k), bv, s4); s5 = _mm512_fmadd_ps(_mm512_loadu_ps(a5 + k), bv, s5);
                s6 = _mm512_fmadd_ps(_mm512_loadu_ps(a6 + k), bv, s6); s7 = _mm512_fmadd_ps(_mm512_loadu_ps(a7 + k), bv, s7);
            }
        } else {
            for (; k + 16 <= n; k += 16) {
                __m512 bv = _mm512_loadu_ps(b + k);
                s0 = _mm512_fmadd_ps(_mm512_loadu_ps(a0 + k), bv, s0); s1 = _mm512_fmadd_ps(_mm512_loadu_ps(a1 + k), bv, s1);
                s2 = _mm512_fmadd_ps(_mm512_loadu_ps(a2 + k), bv, s2); s3 = _mm512_fmadd_ps(_mm512_loadu_ps(a3 + k), bv, s3);
            }
        }
        if (k < n) {
            __mmask16 mk = (__mmask16)((1u << (n - k)) - 1);
            __m512 bv = _mm512_maskz_loadu_ps(mk, b + k);
            s0 = _mm512_fmadd_ps(_mm512_maskz_loadu_ps(mk, a0 + k), bv, s0); s1 = _mm512_fmadd_ps(_mm512_maskz_loadu_ps(mk, a1 + k), bv, s1);
            s2 = _mm512_fmadd_ps(_mm512_maskz_loadu_ps(mk, a2 + k), bv, s2); s3 = _mm512_fmadd_ps(_mm512_maskz_loadu_ps(mk, a3 + k), bv, s3);
            s4 = _mm512_fmadd_ps(_mm512_maskz_loadu_ps(mk, a4 + k), bv, s4); s5 = _mm512_fmadd_ps(_mm512_maskz_loadu_ps(mk, a5 + k), bv, s5);
            s6 = _mm512_fmadd_ps(_mm512_maskz_loadu_ps(mk, a6 + k), bv, s6); s7 = _mm512_fmadd_ps(_mm512_maskz_loadu_ps(mk, a7 + k), bv, s7);
        }
        r[0] = sf__hsum512(s0); r[1] = sf__hsum512(s1); r[2] = sf__hsum512(s2); r[3] = sf__hsum512(s3);
        r[4] = sf__hsum512(s4); r[5] = sf__hsum512(s5); r[6] = sf__hsum512(s6); r[7] = sf__hsum512(s7);
        for (i = 0; i < m; i++) out[i] = r[i];
        return;
    }
#endif
    {
        int i;
        for (i = 0; i < m; i++) out[i] = sf__dot(a[i], b, n);
    }
}

/* e^x for the attention softmaxes: Cody-Waite reduction x = n ln2 + r, |r| <= ln2/2, and a
   degree-6 polynomial for e^r (relative error below 2e-7 for x in [-87, 88]; 0 below). Pure
   float arithmetic, so every platform gives the same bits, faster than libm's expf. */
static float sf__expf(float x)
{
    float n, r, p;
    int32_t i;
    uint32_t bits;
    if (x < -87.0f) return 0.0f;
    if (x > 88.0f) x = 88.0f;
    n = floorf(x * 1.44269504f + 0.5f);
    r = x - n * 0.693359375f;            /* ln2 split in two parts for an exact product */
    r = r + n * 2.12194440e-4f;
    p = 1.0f + r * (1.0f + r * (0.5f + r * (0.166666672f + r * (0.0416666418f + r * (0.00833345205f + r * 0.00138888136f)))));
    i = (int32_t)n + 127;
    bits = (uint32_t)i << 23;
    {
        float scale;
        memcpy(&scale, &bits, 4);
        return p * scale;
    }
}

#if SF__AVX512
/* The lanes [0, r) of a vector, r clipped to 0..16: the mask of a row's tail */
static __mmask16 sf__mask16(int r) { return (__mmask16)(r >= 16 ? 0xFFFF : r > 0 ? (1u << r) - 1 : 0); }

/* Butterfly reductions: every lane ends up holding the sum (max) of all 16 lanes, so results
   stay in registers (a store followed by scalar loads of its lanes stalls store forwarding).
   The _mask_ forms with a defined source avoid GCC 12's -Wmaybe-uninitialized. */
static __m512 sf__v_allsum(__m512 t)
{
    const __mmask16 all = (__mmask16)0xFFFF;
    t = _mm512_add_ps(t, _mm512_mask_shuffle_f32x4(t, all, t, t, _MM_SHUFFLE(1, 0, 3, 2)));
    t = _mm512_add_ps(t, _mm512_mask_shuffle_f32x4(t, all, t, t, _MM_SHUFFLE(2, 3, 0, 1)));
    t = _mm512_add_ps(t, _mm512_mask_permute_ps(t, all, t, _MM_SHUFFLE(1, 0, 3, 2)));
    return _mm512_add_ps(t, _mm512_mask_permute_ps(t, all, t, _MM_SHUFFLE(2, 3, 0, 1)));
}
static __m512 sf__v_allmax(__m512 t)
{
    const __mmask16 all = (__mmask16)0xFFFF;
    t = _mm512_mask_max_ps(t, all, t, _mm512_mask_shuffle_f32x4(t, all, t, t, _MM_SHUFFLE(1, 0, 3, 2)));
    t = _mm512_mask_max_ps(t, all, t, _mm512_mask_shuffle_f32x4(t, all, t, t, _MM_SHUFFLE(2, 3, 0, 1)));
    t = _mm512_mask_max_ps(t, all, t, _mm512_mask_permute_ps(t, all, t, _MM_SHUFFLE(1, 0, 3, 2)));
    return _mm512_mask_max_ps(t, all, t, _mm512_mask_permute_ps(t, all, t, _MM_SHUFFLE(2, 3, 0, 1)));
}
/* e^x lane-wise, the polynomial of sf__expf */
static __m512 sf__v_exp(__m512 x)
{
    const __mmask16 all = (__mmask16)0xFFFF;
    __m512 zero = _mm512_setzero_ps(), n, r, p;
    x = _mm512_mask_max_ps(zero, all, x, _mm512_set1_ps(-87.0f));
    x = _mm512_mask_min_ps(zero, all, x, _mm512_set1_ps(88.0f));
    n = _mm512_mask_roundscale_ps(zero, all, _mm512_fmadd_ps(x, _mm512_set1_ps(1.44269504f), _mm512_set1_ps(0.5f)),
                                  _MM_FROUND_TO_NEG_INF | _MM_FROUND_NO_EXC);
    r = _mm512_fnmadd_ps(n, _mm512_set1_ps(0.693359375f), x);
    r = _mm512_fmadd_ps(n, _mm512_set1_ps(2.12194440e-4f), r);
    p = _mm512_fmadd_ps(r, _mm512_set1_ps(0.00138888136f), _mm512_set1_ps(0.00833345205f));
    p = _mm512_fmadd_ps(r, p, _mm512_set1_ps(0.0416666418f));
    p = _mm512_fmadd_ps(r, p, _mm512_set1_ps(0.166666672f));
    p = _mm512_fmadd_ps(r, p, _mm512_set1_ps(0.5f));
    p = _mm512_fmadd_ps(r, p, _mm512_set1_ps(1.0f));
    p = _mm512_fmadd_ps(r, p, _mm512_set1_ps(1.0f));
    return _mm512_mask_scalef_ps(zero, all, p, n);
}
#endif

/* --- matrix multiply -------------------------------------------------------------------------- */
/* Goto/BLIS-style blocking: op(B) is packed in KC x NR panels, op(A) in MR x KC micro-panels, and
   a register-blocked MR x NR micro-kernel runs over them. The k loop order is fixed, so results do
   not depend on the task split. */
#if SF__AVX512
#define SF__MR 14
#define SF__NR 32
#define SF__MC_DEFAULT 56
#elif SF__AVX2
#define SF__MR 6
#define SF__NR 16
#define SF__MC_DEFAULT 60
#else
#define SF__MR 4
#define SF__NR 16
#define SF__MC_DEFAULT 56
#endif
/* Block sizes measured on Zen 5 (bench matmul at 1024 and 2048): a long KC amortizes the C
   updates, a short MC keeps each task's A block in L2. Overridable for other machines. */
#ifndef SF__KC
#define SF__KC 1024
#endif
#ifndef SF__MC
#define SF__MC SF__MC_DEFAULT   /* a multiple of MR */
#endif
/* A depth up to a quarter past KC is one block, not KC and a short rest: FeaStConv's forward
   product (depth 9 x 128 = 1152) as 1024 + 128 wrote C twice, 20.5-24 against 19.2-19.5 ms */
#define SF__KC_MAX (SF__KC + SF__KC / 4)
#define SF__NC 2048         /* a multiple of every NR above */
#define SF__MCHUNK 12       /* MC blocks handled per compute phase (bounds the A-pack scratch) */
#define SF__MIN_TASKS 8     /* in parallel, split columns too when there are fewer row blocks */
#define SF__PACK_ROWS 128   /* k rows of a B block per packing task */

/* Where a finished MR x NR tile goes: rows [0, h) and columns [0, w) of c, as
   c = alpha tile + beta c on the first k block (c not read when beta is 0) and c += alpha tile
   on the later ones. */
typedef struct sf__tile_out {
    float *c;
    size_t ldc;
    int h, w, first;
    float alpha, beta;
    const float *bias;   /* internal products only (beta 0, one k block): added to every row */
} sf__tile_out;

#if !SF__AVX512
/* The same update from a row-major tile buffer (AVX2 and scalar kernels); the same operations,
   in the same order, as the AVX-512 register form below, so every path rounds alike. */
static void sf__tile_flush(const sf__tile_out *o, const float *tile)
{
    float alpha = o->alpha, beta = o->beta;
    int i, j, w = o->w;
    for (i = 0; i < o->h; i++) {
        float *cr = o->c + (size_t)i * o->ldc;
        const float *tr = tile + i * SF__NR;
        if (!o->first) for (j = 0; j < w; j++) cr[j] += alpha * tr[j];
        else if (beta == 0.0f && o->bias) for (j = 0; j < w; j++) cr[j] = alpha * tr[j] + o->bias[j];
        else if (beta == 0.0f) for (j = 0; j < w; j++) cr[j] = alpha * tr[j];
        else for (j = 0; j < w; j++) cr[j] = alpha * tr[j] + beta * cr[j];
    }
}
#else
/* Row i of a tile straight from its two accumulators: a store of a tile buffer and a scalar
   update loop cost as much as 30 k steps, a quarter of the work at kc = 128. */
static inline void sf__tile_row_out(const sf__tile_out *o, int i, __m512 v0, __m512 v1)
{
    float *cr = o->c + (size_t)i * o->ldc;
    __mmask16 m0 = sf__mask16(o->w), m1 = sf__mask16(o->w - 16);
    if (o->alpha != 1.0f) {   /* 1 x v is v: two multiplies a row saved in most products */
        __m512 va = _mm512_set1_ps(o->alpha);
        v0 = _mm512_mul_ps(va, v0);
        v1 = _mm512_mul_ps(va, v1);
    }
    if (!o->first) {
        v0 = _mm512_add_ps(_mm512_maskz_loadu_ps(m0, cr), v0);
        v1 = _mm512_add_ps(_mm512_maskz_loadu_ps(m1, cr + 16), v1);
    } else if (o->beta != 0.0f) {
        __m512 vb = _mm512_set1_ps(o->beta);
        v0 = _mm512_add_ps(v0, _mm512_mul_ps(vb, _mm512_maskz_loadu_ps(m0, cr)));
        v1 = _mm512_add_ps(v1, _mm512_mul_ps(vb, _mm512_maskz_loadu_ps(m1, cr + 16)));
    } else if (o->bias) {
        v0 = _mm512_add_ps(v0, _mm512_maskz_loadu_ps(m0, o->bias));
        v1 = _mm512_add_ps(v1, _mm512_maskz_loadu_ps(m1, o->bias + 16));
    }
    _mm512_mask_storeu_ps(cr, m0, v0);
    _mm512_mask_storeu_ps(cr + 16, m1, v1);
}
#endif

#if SF__AVX512
/* The 14 x 32 AVX-512 tile, written once for two layouts of A: AT(i) is row i's value at the
   current k, STEP advances A by one k and OUT(i) writes row i of the result. */
#define SF__K_DECL(i) __m512 c##i##0 = _mm512_setzero_ps(), c##i##1 = _mm512_setzero_ps();
#define SF__K_STEP(i, AT) { __m512 ai = _mm512_set1_ps(AT(i)); c##i##0 = _mm512_fmadd_ps(ai, b0, c##i##0); \
                            c##i##1 = _mm512_fmadd_ps(ai, b1, c##i##1); }
#define SF__K_STORE(i) { _mm512_storeu_ps(tile + (i) * 32, c##i##0); _mm512_storeu_ps(tile + (i) * 32 + 16, c##i##1); }
#define SF__K_OUT(i) if ((i) < o->h) sf__tile_row_out(o, i, c##i##0, c##i##1);
#define SF__K_TILE(AT, STEP, OUT)                                                                             \
    SF__K_DECL(0) SF__K_DECL(1) SF__K_DECL(2) SF__K_DECL(3) SF__K_DECL(4) SF__K_DECL(5) SF__K_DECL(6)        \
    SF__K_DECL(7) SF__K_DECL(8) SF__K_DECL(9) SF__K_DECL(10) SF__K_DECL(11) SF__K_DECL(12) SF__K_DECL(13)    \
    for (k = 0; k < kc; k++) {                                                                                \
        __m512 b0 = _mm512_loadu_ps(b), b1 = _mm512_loadu_ps(b + 16);                                         \
        SF__K_STEP(0, AT) SF__K_STEP(1, AT) SF__K_STEP(2, AT) SF__K_STEP(3, AT) SF__K_STEP(4, AT)             \
        SF__K_STEP(5, AT) SF__K_STEP(6, AT) SF__K_STEP(7, AT) SF__K_STEP(8, AT) SF__K_STEP(9, AT)             \
        SF__K_STEP(10, AT) SF__K_STEP(11, AT) SF__K_STEP(12, AT) SF__K_STEP(13, AT)                           \
        STEP;                                                                                                 \
        b += 32;                                                                                              \
    }                                                                                                         \
    OUT(0) OUT(1) OUT(2) OUT(3) OUT(4) OUT(5) OUT(6) OUT(7) OUT(8) OUT(9) OUT(10) OUT(11) OUT(12) OUT(13)
#define SF__AT_PACKED(i) a[i]
#define SF__AT_ROWS(i) r##i[k]

/* Reads 14 rows of a row-major A in place (no packing): for narrow or short products packing A
   costs as much as the arithmetic. */
static void sf__gemm_kernel_rows(int kc, const float *a, size_t lda, const float *b, const sf__tile_out *o)
{
    /* one pointer per row: indexing a with i * lda at every k would cost a multiply per load */
    const float *r0 = a, *r1 = r0 + lda, *r2 = r1 + lda, *r3 = r2 + lda, *r4 = r3 + lda, *r5 = r4 + lda, *r6 = r5 + lda,
                *r7 = r6 + lda, *r8 = r7 + lda, *r9 = r8 + lda, *r10 = r9 + lda, *r11 = r10 + lda, *r12 = r11 + lda,
                *r13 = r12 + lda;
    int k;
    SF__K_TILE(SF__AT_ROWS, (void)0, SF__K_OUT)
}
#endif

#if SF__AVX512
/* The same for op(A) = A^T read in place: row i's value at step k is a[k * lda + i], so the
   tile's 14 values of a step are contiguous and A needs no packing. Each step is a row of A
   of its own: with rows KBs apart (FeaStConv's s^T dy, 4.6 KB) the hardware prefetchers, which
   stop at page boundaries, miss them, so the lines 32 steps ahead are prefetched (the dW
   product at 128-128 went from 23 to 20.5 ms). The address is formed as an integer: it may lie
   past the end of A, and a prefetch never faults. */
#define SF__PF_COLS(p) _mm_prefetch((const char *)(p), _MM_HINT_T0)
static void sf__gemm_kernel_cols(int kc, const float *a, size_t lda, const float *b, const sf__tile_out *o)
{
    uintptr_t ahead = (uintptr_t)(32 * lda * sizeof(float));
    int k;
    SF__K_TILE(SF__AT_PACKED, { SF__PF_COLS((uintptr_t)a + ahead); SF__PF_COLS((uintptr_t)(a + 13) + ahead); a += lda; }, SF__K_OUT)
}
#undef SF__PF_COLS
#endif

/* the tile sum over kc of a[k][0..MR) (outer) b[k][0..NR), written out through o */
static void sf__gemm_kernel(int kc, const float *a, const float *b, const sf__tile_out *o)
{
#if SF__AVX512
    int k;
    SF__K_TILE(SF__AT_PACKED, a += 14, SF__K_OUT)
#elif SF__AVX2
#undef SF__K_DECL
#undef SF__K_STEP
#undef SF__K_STORE
#define SF__K_DECL(i) __m256 c##i##0 = _mm256_setzero_ps(), c##i##1 = _mm256_setzero_ps();
#define SF__K_STEP(i) { __m256 ai = _mm256_broadcast_ss(a + i); c##i##0 = _mm256_fmadd_ps(ai, b0, c##i##0); \
                        c##i##1 = _mm256_fmadd_ps(ai, b1, c##i##1); }
#define SF__K_STORE(i) { _mm256_storeu_ps(tile + (i) * 16, c##i##0); _mm256_storeu_ps(tile + (i) * 16 + 8, c##i##1); }
    float tile[SF__MR * SF__NR];
    int k;
    SF__K_DECL(0) SF__K_DECL(1) SF__K_DECL(2) SF__K_DECL(3) SF__K_DECL(4) SF__K_DECL(5)
    for (k = 0; k < kc; k++) {
        __m256 b0 = _mm256_loadu_ps(b), b1 = _mm256_loadu_ps(b + 8);
        SF__K_STEP(0) SF__K_STEP(1) SF__K_STEP(2) SF__K_STEP(3) SF__K_STEP(4) SF__K_STEP(5)
        a += 6;
        b += 16;
    }
    SF__K_STORE(0) SF__K_STORE(1) SF__K_STORE(2) SF__K_STORE(3) SF__K_STORE(4) SF__K_STORE(5)
    sf__tile_flush(o, tile);
#undef SF__K_DECL
#undef SF__K_STEP
#undef SF__K_STORE
#else
    float acc[SF__MR][SF__NR];
    int k, i, j;
    memset(acc, 0, sizeof acc);
    for (k = 0; k < kc; k++, a += SF__MR, b += SF__NR)
        for (i = 0; i < SF__MR; i++)
            for (j = 0; j < SF__NR; j++) acc[i][j] += a[i] * b[j];
    sf__tile_flush(o, &acc[0][0]);
#endif
}

typedef struct sf__gemm_job {
    int trans_a, trans_b, m, n, k, lda, ldb, ldc;
    const float *a, *b;
    float *c, alpha, beta;
    float *bpack, *apack;        /* apack: one MC x KC slot per task */
    const float *bias;           /* NULL, or (internal, one k block, beta 0) C = A B + bias rows */
    int jc, nc, pc, kc, first;   /* current column block and k block */
    int ic0, n_ic, n_jg, panels_per_group;
} sf__gemm_job;

/* Packs op(B)[pc.., jc..] into NR-wide panels; task = one group of 8 panels. */
static void sf__gemm_pack_b(void *arg, int task)
{
    sf__gemm_job *g = (sf__gemm_job *)arg;
    int n_panels = (g->nc + SF__NR - 1) / SF__NR, k0 = task * SF__PACK_ROWS, k1 = k0 + SF__PACK_ROWS, p, k, j;
    if (k1 > g->kc) k1 = g->kc;
    if (!g->trans_b) {
        /* row k of B across all panels: one contiguous read of the block's row */
        for (k = k0; k < k1; k++) {
            const float *src = g->b + (size_t)(g->pc + k) * g->ldb + g->jc;
            for (p = 0; p < n_panels; p++) {
                float *dst = g->bpack + ((size_t)p * g->kc + k) * SF__NR;
                const float *sp = src + p * SF__NR;
                int w = g->nc - p * SF__NR < SF__NR ? g->nc - p * SF__NR : SF__NR;
#if SF__AVX512
                /* NR = 32: two (masked, zero padded) vector copies */
                __mmask16 m0 = sf__mask16(w), m1 = sf__mask16(w - 16);
                _mm512_storeu_ps(dst, _mm512_maskz_loadu_ps(m0, sp));
                _mm512_storeu_ps(dst + 16, _mm512_maskz_loadu_ps(m1, sp + 16));
#else
                for (j = 0; j < w; j++) dst[j] = sp[j];
                for (; j < SF__NR; j++) dst[j] = 0.0f;
#endif
            }
        }
        return;
    }
    /* op(B) = B^T: column j of a panel is a contiguous run of row j0 + j of B */
    for (p = 0; p < n_panels; p++) {
        float *dst = g->bpack + (size_t)p * SF__NR * g->kc;
        int j0 = g->jc + p * SF__NR, w = g->nc - p * SF__NR < SF__NR ? g->nc - p * SF__NR : SF__NR;
        for (j = 0; j < SF__NR; j++) {
            const float *src = g->b + (size_t)(j0 + j) * g->ldb + g->pc;
            if (j < w) for (k = k0; k < k1; k++) dst[(size_t)k * SF__NR + j] = src[k];
            else for (k = k0; k < k1; k++) dst[(size_t)k * SF__NR + j] = 0.0f;
        }
    }
}

/* One task: rows [i0, i0 + mc) of a row block, columns of one panel group. */
static void sf__gemm_compute(void *arg, int task)
{
    sf__gemm_job *g = (sf__gemm_job *)arg;
    int ib = task / g->n_jg, jg = task % g->n_jg;
    int i0 = (g->ic0 + ib) * SF__MC, mc = g->m - i0 < SF__MC ? g->m - i0 : SF__MC;
    int n_panels = (g->nc + SF__NR - 1) / SF__NR;
    int p0 = jg * g->panels_per_group, p1 = p0 + g->panels_per_group;
    float *apack = g->apack + (size_t)task * SF__MC * (size_t)g->kc;
    sf__tile_out out;
    int ir, p, k, i, direct = 0;
    (void)direct;
    if (p1 > n_panels) p1 = n_panels;
    if (p0 >= p1) return;
    out.ldc = (size_t)g->ldc; out.first = g->first; out.alpha = g->alpha; out.beta = g->beta; out.bias = NULL;
    /* pack A rows i0..i0+mc, k pc..pc+kc into MR-row micro-panels (zero padded); a narrow
       product (at most 4 column panels) or a short one (k <= 128) reads full micro-panels of A
       in place, row-major or transposed */
#if SF__AVX512
    direct = p1 - p0 <= 4 || g->kc <= 128;
#endif
    for (ir = 0; ir < mc; ir += SF__MR) {
#if SF__AVX512
        if (direct && mc - ir >= SF__MR) continue;
#endif
        float *dst = apack + (size_t)ir * g->kc;
        int h = mc - ir < SF__MR ? mc - ir : SF__MR;
        for (k = 0; k < g->kc; k++, dst += SF__MR) {
            if (!g->trans_a) {
                const float *src = g->a + (size_t)(i0 + ir) * g->lda + g->pc + k;
                for (i = 0; i < h; i++) dst[i] = src[(size_t)i * g->lda];
            } else {
                /* a short contiguous run per k: a masked vector copy, not a memcpy call */
                const float *src = g->a + (size_t)(g->pc + k) * g->lda + i0 + ir;
#if SF__AVX512
                __mmask16 mk = (__mmask16)((1u << h) - 1);
                _mm512_mask_storeu_ps(dst, (__mmask16)((1u << SF__MR) - 1), _mm512_maskz_loadu_ps(mk, src));
                continue;
#else
                for (i = 0; i < h; i++) dst[i] = src[i];
#endif
            }
            for (i = h; i < SF__MR; i++) dst[i] = 0.0f;
        }
    }
    for (p = p0; p < p1; p++) {
        const float *bp = g->bpack + (size_t)p * SF__NR * g->kc;
        int j0 = g->jc + p * SF__NR, w = g->nc - p * SF__NR < SF__NR ? g->nc - p * SF__NR : SF__NR;
        out.bias = g->bias ? g->bias + j0 : NULL;
        for (ir = 0; ir < mc; ir += SF__MR) {
            out.c = g->c + (size_t)(i0 + ir) * g->ldc + j0;
            out.h = mc - ir < SF__MR ? mc - ir : SF__MR;
            out.w = w;
#if SF__AVX512
            if (direct && out.h == SF__MR && !g->trans_a)
                sf__gemm_kernel_rows(g->kc, g->a + (size_t)(i0 + ir) * g->lda + g->pc, (size_t)g->lda, bp, &out);
            else if (direct && out.h == SF__MR)
                sf__gemm_kernel_cols(g->kc, g->a + (size_t)g->pc * g->lda + i0 + ir, (size_t)g->lda, bp, &out);
            else
#endif
            sf__gemm_kernel(g->kc, apack + (size_t)ir * g->kc, bp, &out);
        }
    }
}

/* --- thin products ---------------------------------------------------------------------------
   With at most SF__THIN rows (a few samples through a linear layer) or a depth of at most
   SF__THIN (a rank-k weight-gradient update) the product is bound by reading B or writing C:
   streaming them once with dot products and axpys beats packing. Tasks own disjoint parts of
   C and sum over k in order, so the results do not depend on the thread count either. */
#define SF__THIN 8
#define SF__AX_ROWS 16     /* rows of B per block of the few-row product (C += A B) */
typedef struct sf__thin_job {
    int trans_a, trans_b, m, n, k, lda, ldb, ldc, n_tasks;
    const float *a, *b;          /* a: op(A) as m contiguous rows of k when gathered */
    float *c, alpha, beta;
    const float *bt;             /* small k with trans_b: op(B) gathered as k rows of n */
    int stream;                  /* write C with non-temporal stores (beta 0, aligned, large) */
} sf__thin_job;

static void sf__thin_scale_rows(const sf__thin_job *g, int i0, int i1, int j0, int j1)
{
    int i, j;
    for (i = i0; i < i1; i++) {
        float *cr = g->c + (size_t)i * g->ldc;
        if (g->beta == 0.0f) for (j = j0; j < j1; j++) cr[j] = 0.0f;
        else if (g->beta != 1.0f) for (j = j0; j < j1; j++) cr[j] *= g->beta;
    }
}

/* c[0..n) += alpha * sum of a[t * as] * b[t * ldb ..] over the next min(left, 4) rows of B,
   in order: four rows in one pass. Zero coefficients are multiplied like any other (0 times
   an infinity is NaN, as in BLAS), so every kernel of the thin products computes the same. */
static void sf__thin_update(float *c, float alpha, const float *a, size_t as, const float *b, size_t ldb, int left, int n)
{
    float co[4];
    int t, cnt = left < 4 ? left : 4;
    for (t = 0; t < cnt; t++) co[t] = alpha * a[(size_t)t * as];
    if (cnt == 4) { sf__axpy4(c, co, b, b + ldb, b + 2 * ldb, b + 3 * ldb, n); return; }
    for (t = 0; t < cnt; t++) sf__axpy(c, co[t], b + (size_t)t * ldb, n);
}

#if SF__AVX512
/* The AVX-512 kernels of the thin products at a few rows (an FC layer at batch 8: each value
   of W feeds only 8 multiply-adds, so these are about streaming W through as fast as DRAM
   gives it). With one row of W per pass and 8 loads of A per vector of W, the three products
   of the F1-16 FC layers ran at 7-12 GB/s; these kernels keep more sums in registers, load
   each vector once (SF__KEEP), and write a large C with streaming stores. Prefetching the rows
   to come helps the C += A B form only (in the dot form it measured slower). */

/* o[r][i] = sf__dot(a[i], b + r ldb, n) for six rows of B and four rows of A, bit for bit:
   each vector loaded feeds four or six FMAs (24 sums in registers). SF__KEEP pins every loaded
   vector in a register: left alone, GCC folds the loads of A into each of their FMAs, and three
   times the loads made the loop load-bound at half the FMA rate. Eight rows of A take two
   passes; the second finds the six rows of B (at most 48 KB) in L1 or L2. */
static void sf__dot6x4(const float *const *a, const float *b, size_t ldb, int n, float (*o)[4])
{
    const float *a0 = a[0], *a1 = a[1], *a2 = a[2], *a3 = a[3], *b0 = b, *b1 = b0 + ldb, *b2 = b1 + ldb, *b3 = b2 + ldb,
                *b4 = b3 + ldb, *b5 = b4 + ldb;
    __m512 z = _mm512_setzero_ps();
    __m512 s00 = z, s01 = z, s02 = z, s03 = z, s04 = z, s05 = z, s10 = z, s11 = z, s12 = z, s13 = z, s14 = z, s15 = z;
    __m512 s20 = z, s21 = z, s22 = z, s23 = z, s24 = z, s25 = z, s30 = z, s31 = z, s32 = z, s33 = z, s34 = z, s35 = z;
    __mmask16 mk = sf__mask16(n % 16);
    int k;
    /* the body unmasked (masked loads measured slower), the tail masked */
#define SF__DOT6_ROW(r, LOAD)                                                                                         \
    { __m512 v = LOAD(b##r + k); SF__KEEP(v);                                                                         \
      s0##r = _mm512_fmadd_ps(x0, v, s0##r); s1##r = _mm512_fmadd_ps(x1, v, s1##r);                                   \
      s2##r = _mm512_fmadd_ps(x2, v, s2##r); s3##r = _mm512_fmadd_ps(x3, v, s3##r); }
#define SF__DOT6_STEP(LOAD)                                                                                           \
    { __m512 x0 = LOAD(a0 + k), x1 = LOAD(a1 + k), x2 = LOAD(a2 + k), x3 = LOAD(a3 + k);                              \
      SF__KEEP(x0); SF__KEEP(x1); SF__KEEP(x2); SF__KEEP(x3);                                                         \
      SF__DOT6_ROW(0, LOAD) SF__DOT6_ROW(1, LOAD) SF__DOT6_ROW(2, LOAD) SF__DOT6_ROW(3, LOAD) SF__DOT6_ROW(4, LOAD)   \
      SF__DOT6_ROW(5, LOAD) }
#define SF__LOAD_TAIL(p) _mm512_maskz_loadu_ps(mk, p)
    for (k = 0; k + 16 <= n; k += 16) SF__DOT6_STEP(_mm512_loadu_ps)
    if (k < n) SF__DOT6_STEP(SF__LOAD_TAIL)
#undef SF__LOAD_TAIL
#undef SF__DOT6_STEP
#undef SF__DOT6_ROW
#define SF__DOT6_OUT(r) o[r][0] = sf__hsum512(s0##r); o[r][1] = sf__hsum512(s1##r); o[r][2] = sf__hsum512(s2##r); o[r][3] = sf__hsum512(s3##r);
    SF__DOT6_OUT(0) SF__DOT6_OUT(1) SF__DOT6_OUT(2) SF__DOT6_OUT(3) SF__DOT6_OUT(4) SF__DOT6_OUT(5)
#undef SF__DOT6_OUT
}

/* Rows [i, i + 3) of C = beta C + alpha A B for a depth k <= 8, one pass over each row: every
   vector of C is written once, and each vector of B's k rows (from L2 when long) feeds three
   rows. The per-element chain is sf__thin_update's (beta first, then the depth in order). A
   C far larger than the caches (a weight gradient of an FC layer) is written with streaming
   stores: it is evicted before anyone reads it anyway, and they skip the read for ownership. */
static void sf__thin_rows3(const sf__thin_job *g, const float *b, size_t ldb, int i)
{
    float co[3][SF__THIN];
    float *c0 = g->c + (size_t)i * g->ldc, *c1 = c0 + g->ldc, *c2 = c1 + g->ldc;
    __m512 vb = _mm512_set1_ps(g->beta);
    __mmask16 mk = (__mmask16)0xFFFF;
    int r, kk, j = 0, n = g->n;
    for (r = 0; r < 3; r++)
        for (kk = 0; kk < g->k; kk++)
            co[r][kk] = g->alpha * (g->trans_a ? g->a[(size_t)kk * g->lda + i + r] : g->a[(size_t)(i + r) * g->lda + kk]);
    if (g->k == SF__THIN && g->beta == 0.0f) {
        /* depth 8 into a fresh C (a weight gradient at batch 8): the 24 coefficients stay in
           registers and each row of B is loaded once per vector (left to itself, GCC reloads
           a broadcast for every FMA: 32 loads per 3 vectors of C, and the loop is load-bound) */
#define SF__R3_CO(r) __m512 q##r##0 = _mm512_set1_ps(co[r][0]), q##r##1 = _mm512_set1_ps(co[r][1]), q##r##2 = _mm512_set1_ps(co[r][2]), \
                            q##r##3 = _mm512_set1_ps(co[r][3]), q##r##4 = _mm512_set1_ps(co[r][4]), q##r##5 = _mm512_set1_ps(co[r][5]), \
                            q##r##6 = _mm512_set1_ps(co[r][6]), q##r##7 = _mm512_set1_ps(co[r][7]);
        SF__R3_CO(0) SF__R3_CO(1) SF__R3_CO(2)
#undef SF__R3_CO
        for (; j + 16 <= n; j += 16) {
            __m512 x0 = _mm512_setzero_ps(), x1 = x0, x2 = x0, bv;
#define SF__R3_K(t) bv = _mm512_loadu_ps(b + (size_t)(t) * ldb + j); SF__KEEP(bv);                                  \
            x0 = _mm512_fmadd_ps(q0##t, bv, x0); x1 = _mm512_fmadd_ps(q1##t, bv, x1); x2 = _mm512_fmadd_ps(q2##t, bv, x2);
            SF__R3_K(0) SF__R3_K(1) SF__R3_K(2) SF__R3_K(3) SF__R3_K(4) SF__R3_K(5) SF__R3_K(6) SF__R3_K(7)
#undef SF__R3_K
            if (g->stream) { _mm512_stream_ps(c0 + j, x0); _mm512_stream_ps(c1 + j, x1); _mm512_stream_ps(c2 + j, x2); }
            else { _mm512_storeu_ps(c0 + j, x0); _mm512_storeu_ps(c1 + j, x1); _mm512_storeu_ps(c2 + j, x2); }
        }
    }
    for (; j < n; j += 16) {
        __m512 x0, x1, x2;
        if (j + 16 > n) mk = (__mmask16)((1u << (n - j)) - 1);
        if (g->beta == 0.0f) { x0 = _mm512_setzero_ps(); x1 = x0; x2 = x0; }
        else {
            x0 = _mm512_maskz_loadu_ps(mk, c0 + j); x1 = _mm512_maskz_loadu_ps(mk, c1 + j); x2 = _mm512_maskz_loadu_ps(mk, c2 + j);
            if (g->beta != 1.0f) { x0 = _mm512_mul_ps(x0, vb); x1 = _mm512_mul_ps(x1, vb); x2 = _mm512_mul_ps(x2, vb); }
        }
        for (kk = 0; kk < g->k; kk++) {
            __m512 bv = _mm512_maskz_loadu_ps(mk, b + (size_t)kk * ldb + j);
            x0 = _mm512_fmadd_ps(_mm512_set1_ps(co[0][kk]), bv, x0);
            x1 = _mm512_fmadd_ps(_mm512_set1_ps(co[1][kk]), bv, x1);
            x2 = _mm512_fmadd_ps(_mm512_set1_ps(co[2][kk]), bv, x2);
        }
        if (g->stream && mk == (__mmask16)0xFFFF) { _mm512_stream_ps(c0 + j, x0); _mm512_stream_ps(c1 + j, x1); _mm512_stream_ps(c2 + j, x2); } else
        { _mm512_mask_storeu_ps(c0 + j, mk, x0); _mm512_mask_storeu_ps(c1 + j, mk, x1); _mm512_mask_storeu_ps(c2 + j, mk, x2); }
    }
    if (g->stream) _mm_sfence();   /* the stores are weakly ordered: done before the task ends */
}

/* C rows i < m (at most 8), 48 columns from c, += the sum over t < kn of co[t][i] times row t
   of B, in order of t: the chain of sf__axpy per element, with the 8 x 48 block of C in
   registers for all kn rows (the per-row axpys read and wrote C from L2 for every 4 rows of B,
   and ran at 12 GB/s of B). LOAD is an unmasked load for whole blocks and a masked one
   (m0..m2) for the last; rows from m on are computed from zero coefficients and not stored.
   pf (when not 0): the offset of the rows to prefetch into L2, three lines per row of B read. */
static void sf__axpy8x48(float *c, size_t ldc, int m, const float (*co)[8], int kn, const float *b, size_t ldb,
                         __mmask16 m0, __mmask16 m1, __mmask16 m2, size_t pf)
{
    __m512 z = _mm512_setzero_ps();
    __m512 c00 = z, c01 = z, c02 = z, c10 = z, c11 = z, c12 = z, c20 = z, c21 = z, c22 = z, c30 = z, c31 = z, c32 = z;
    __m512 c40 = z, c41 = z, c42 = z, c50 = z, c51 = z, c52 = z, c60 = z, c61 = z, c62 = z, c70 = z, c71 = z, c72 = z;
    int t, full = (m0 & m1 & m2) == (__mmask16)0xFFFF;
#define SF__AX8_IN(i) if (i < m) { const float *ci = c + (size_t)(i) * ldc;                                          \
        c##i##0 = _mm512_maskz_loadu_ps(m0, ci); c##i##1 = _mm512_maskz_loadu_ps(m1, ci + 16);                        \
        c##i##2 = _mm512_maskz_loadu_ps(m2, ci + 32); }
#define SF__AX8_OUT(i) if (i < m) { float *ci = c + (size_t)(i) * ldc;                                                \
        _mm512_mask_storeu_ps(ci, m0, c##i##0); _mm512_mask_storeu_ps(ci + 16, m1, c##i##1);                          \
        _mm512_mask_storeu_ps(ci + 32, m2, c##i##2); }
#define SF__AX8_FMA(i) { __m512 a = _mm512_set1_ps(co[t][i]); SF__KEEP(a);                                            \
        c##i##0 = _mm512_fmadd_ps(a, b0, c##i##0); c##i##1 = _mm512_fmadd_ps(a, b1, c##i##1);                         \
        c##i##2 = _mm512_fmadd_ps(a, b2, c##i##2); }
#define SF__AX8_STEP(LOAD0, LOAD1, LOAD2)                                                                             \
    for (t = 0; t < kn; t++) {                                                                                        \
        const float *bt = b + (size_t)t * ldb;                                                                        \
        __m512 b0 = LOAD0(bt), b1 = LOAD1(bt + 16), b2 = LOAD2(bt + 32);                                              \
        if (pf) { const char *pt = (const char *)(bt + pf);                                                           \
                  _mm_prefetch(pt, _MM_HINT_T1); _mm_prefetch(pt + 64, _MM_HINT_T1); _mm_prefetch(pt + 128, _MM_HINT_T1); } \
        SF__KEEP(b0); SF__KEEP(b1); SF__KEEP(b2);                                                                     \
        SF__AX8_FMA(0) SF__AX8_FMA(1) SF__AX8_FMA(2) SF__AX8_FMA(3) SF__AX8_FMA(4) SF__AX8_FMA(5) SF__AX8_FMA(6)      \
        SF__AX8_FMA(7)                                                                                                \
    }
#define SF__AX8_L0(p) _mm512_maskz_loadu_ps(m0, p)
#define SF__AX8_L1(p) _mm512_maskz_loadu_ps(m1, p)
#define SF__AX8_L2(p) _mm512_maskz_loadu_ps(m2, p)
    SF__AX8_IN(0) SF__AX8_IN(1) SF__AX8_IN(2) SF__AX8_IN(3) SF__AX8_IN(4) SF__AX8_IN(5) SF__AX8_IN(6) SF__AX8_IN(7)
    if (full) SF__AX8_STEP(_mm512_loadu_ps, _mm512_loadu_ps, _mm512_loadu_ps)
    else SF__AX8_STEP(SF__AX8_L0, SF__AX8_L1, SF__AX8_L2)
    SF__AX8_OUT(0) SF__AX8_OUT(1) SF__AX8_OUT(2) SF__AX8_OUT(3) SF__AX8_OUT(4) SF__AX8_OUT(5) SF__AX8_OUT(6) SF__AX8_OUT(7)
#undef SF__AX8_IN
#undef SF__AX8_OUT
#undef SF__AX8_FMA
#undef SF__AX8_STEP
#undef SF__AX8_L0
#undef SF__AX8_L1
#undef SF__AX8_L2
}
#endif

static void sf__thin_task(void *arg, int task)
{
    const sf__thin_job *g = (const sf__thin_job *)arg;
    int i, j, kk;
    if (g->m <= SF__THIN) {
        /* few rows: the task owns columns [j0, j1) of C, cut at multiples of 16 so that every
           column sits in the same lane of sf__axpy's vector body (or its tail) for any split */
        int j0 = (int)((long long)g->n * task / g->n_tasks) & ~15, j1 = task + 1 == g->n_tasks ? g->n : (int)((long long)g->n * (task + 1) / g->n_tasks) & ~15;
        if (g->trans_b) {
            /* C[i, j] = dot(A row i, B row j): each row of B is read once for all m rows
               (splitting the depth to keep A in L1 measured slower: B's rows then stream in
               pieces) */
            const float *ar[SF__THIN];
            float d[SF__THIN];
            for (i = 0; i < g->m; i++) ar[i] = g->a + (size_t)i * g->k;
            j = j0;
#if SF__AVX512
            /* (one row: sf__dot's two loads per vector of W streamed faster, 40 vs 30 GB/s) */
            for (; g->m > 1 && j + 6 <= j1; j += 6) {
                float d6[6][4];
                int h, r;
                for (h = 0; h < g->m; h += 4) {
                    const float *a4[4];
                    for (i = 0; i < 4; i++) a4[i] = ar[h + i < g->m ? h + i : h];   /* rows past m repeat one, unused */
                    sf__dot6x4(a4, g->b + (size_t)j * g->ldb, (size_t)g->ldb, g->k, d6);
                    for (r = 0; r < 6; r++)
                        for (i = h; i < g->m && i < h + 4; i++) {
                            float *cij = g->c + (size_t)i * g->ldc + j + r;
                            *cij = g->beta == 0.0f ? g->alpha * d6[r][i - h] : g->alpha * d6[r][i - h] + g->beta * *cij;
                        }
                }
            }
#endif
            for (; j < j1; j++) {
                sf__dotn(ar, g->m, g->b + (size_t)j * g->ldb, g->k, d);
                for (i = 0; i < g->m; i++) {
                    float *cij = g->c + (size_t)i * g->ldc + j;
                    *cij = g->beta == 0.0f ? g->alpha * d[i] : g->alpha * d[i] + g->beta * *cij;
                }
            }
            return;
        }
        sf__thin_scale_rows(g, 0, g->m, j0, j1);
#if SF__AVX512
        /* blocks of SF__AX_ROWS rows of B, swept in strips of 48 columns */
        for (kk = 0; kk < g->k; kk += SF__AX_ROWS) {
            int kn = g->k - kk < SF__AX_ROWS ? g->k - kk : SF__AX_ROWS, t;
            float co[SF__AX_ROWS][8];
            for (t = 0; t < kn; t++)
                for (i = 0; i < 8; i++) co[t][i] = i < g->m ? g->alpha * g->a[(size_t)i * g->k + kk + t] : 0.0f;
            for (j = j0; j < j1; j += 48) {
                int w = j1 - j < 48 ? j1 - j : 48;
                /* prefetch into L2 meanwhile: the same strip of the next block's rows, or when a
                   block's rows pass 256 KB (too far ahead to stay in L2) the strip 8 ahead in
                   these rows; 14 -> 18 GB/s of B at 8192 x 2048 and 15 -> 18 at 1536 x 8192 */
                size_t pf = (size_t)g->ldb * SF__AX_ROWS >= ((size_t)1 << 16) ? (j + 48 * 9 <= j1 ? (size_t)48 * 8 : 0)
                            : kk + 2 * SF__AX_ROWS <= g->k && w == 48 ? (size_t)SF__AX_ROWS * g->ldb : 0;
                sf__axpy8x48(g->c + j, (size_t)g->ldc, g->m, (const float (*)[8])co, kn, g->b + (size_t)kk * g->ldb + j, (size_t)g->ldb,
                             sf__mask16(w), sf__mask16(w - 16), sf__mask16(w - 32), pf);
            }
        }
#else
        for (kk = 0; kk < g->k; kk += 4) {
            const float *bk = g->b + (size_t)kk * g->ldb + j0;
            for (i = 0; i < g->m; i++) {
                const float *ai = g->a + (size_t)i * g->k + kk;
                sf__thin_update(g->c + (size_t)i * g->ldc + j0, g->alpha, ai, 1, bk, (size_t)g->ldb, g->k - kk, j1 - j0);
            }
        }
#endif
        return;
    }
    /* shallow: the task owns rows [i0, i1) of C, a rank-k update of each */
    {
        int i0 = (int)((long long)g->m * task / g->n_tasks), i1 = (int)((long long)g->m * (task + 1) / g->n_tasks);
        const float *b = g->trans_b ? g->bt : g->b;
        size_t ldb = g->trans_b ? (size_t)g->n : (size_t)g->ldb;
        i = i0;
#if SF__AVX512
        for (; i + 3 <= i1; i += 3) sf__thin_rows3(g, b, ldb, i);
#endif
        for (; i < i1; i++) {
            sf__thin_scale_rows(g, i, i + 1, 0, g->n);   /* row by row: still in cache for its updates */
            for (kk = 0; kk < g->k; kk += 4) {
                const float *ai = g->trans_a ? g->a + (size_t)kk * g->lda + i : g->a + (size_t)i * g->lda + kk;
                sf__thin_update(g->c + (size_t)i * g->ldc, g->alpha, ai, g->trans_a ? (size_t)g->lda : 1, b + (size_t)kk * ldb, ldb,
                                g->k - kk, g->n);
            }
        }
    }
}

static sf_result sf__gemm_thin(sf_context *ctx, int trans_a, int trans_b, int m, int n, int k, float alpha,
                               const float *a, int lda, const float *b, int ldb, float beta, float *c, int ldc)
{
    sf__thin_job g;
    int i, kk, j;
    memset(&g, 0, sizeof g);
    g.trans_a = trans_a; g.trans_b = trans_b; g.m = m; g.n = n; g.k = k; g.lda = lda; g.ldb = ldb; g.ldc = ldc;
    g.a = a; g.b = b; g.c = c; g.alpha = alpha; g.beta = beta;
    if (m <= SF__THIN) {
        /* op(A) as m contiguous rows (a copy unless A already is one) */
        if (trans_a || lda != k) {
            float *ar = sf__scratch(ctx, (size_t)m * k);
            if (!ar) return SF_ERR_NOMEM;
            for (i = 0; i < m; i++)
                for (kk = 0; kk < k; kk++) ar[(size_t)i * k + kk] = trans_a ? a[(size_t)kk * lda + i] : a[(size_t)i * lda + kk];
            g.a = ar;
        }
        g.n_tasks = ctx->parallel_for ? (n / 256 < 32 ? (n / 256 > 0 ? n / 256 : 1) : 32) : 1;
    } else {
        if (trans_b) {
            float *bt = sf__scratch(ctx, (size_t)k * n);
            if (!bt) return SF_ERR_NOMEM;
            for (kk = 0; kk < k; kk++)
                for (j = 0; j < n; j++) bt[(size_t)kk * n + j] = b[(size_t)j * ldb + kk];
            g.bt = bt;
        }
        g.n_tasks = ctx->parallel_for ? (m < 32 ? m : 32) : 1;
        g.stream = beta == 0.0f && ((uintptr_t)c & 63) == 0 && ldc % 16 == 0 && (size_t)m * (size_t)ldc >= ((size_t)2 << 20);
    }
    sf_parallel_run(ctx, g.n_tasks, sf__thin_task, &g);
    return SF_OK;
}

/* The rows of C for one packed block of op(B) (g->jc, g->pc, g->kc, g->nc set, g->bpack filled) */
static void sf__gemm_rows(sf_context *ctx, sf__gemm_job *g)
{
    int n_ib_total = (g->m + SF__MC - 1) / SF__MC, n_panels = (g->nc + SF__NR - 1) / SF__NR;
    int max_tasks = ctx->parallel_for ? SF__MCHUNK + 2 * SF__MIN_TASKS : SF__MCHUNK;
    for (g->ic0 = 0; g->ic0 < n_ib_total; g->ic0 += SF__MCHUNK) {
        g->n_ic = n_ib_total - g->ic0 < SF__MCHUNK ? n_ib_total - g->ic0 : SF__MCHUNK;
        /* The split never changes the arithmetic (every C tile sums its k blocks in the same
           order), so it may follow the threading: serially one task per row block, in
           parallel enough tasks to balance the load. */
        g->n_jg = ctx->parallel_for ? (SF__MIN_TASKS + g->n_ic - 1) / g->n_ic : 1;
        if (g->n_jg > n_panels) g->n_jg = n_panels;
        if (g->n_ic * g->n_jg > max_tasks) g->n_jg = max_tasks / g->n_ic;
        if (g->n_jg < 1) g->n_jg = 1;
        SF_ASSERT(g->n_ic * g->n_jg <= max_tasks);
        g->panels_per_group = (n_panels + g->n_jg - 1) / g->n_jg;
        sf_parallel_run(ctx, g->n_ic * g->n_jg, sf__gemm_compute, g);
    }
}

/* Scratch for a product with n columns and depth k: one packed block of B, then one A slot
   per task (n_ic <= SF__MCHUNK <= the task count, always) */
static sf_result sf__gemm_scratch(sf_context *ctx, sf__gemm_job *g, int n, int k)
{
    int n_panels_max = ((n < SF__NC ? n : SF__NC) + SF__NR - 1) / SF__NR, kc_max = k <= SF__KC_MAX ? k : SF__KC;
    int max_tasks = ctx->parallel_for ? SF__MCHUNK + 2 * SF__MIN_TASKS : SF__MCHUNK;
    size_t bfloats = (size_t)n_panels_max * SF__NR * (size_t)kc_max;
    float *scratch = sf__scratch(ctx, bfloats + (size_t)max_tasks * SF__MC * (size_t)kc_max + 16);
    if (!scratch) return SF_ERR_NOMEM;
    g->bpack = scratch;
    g->apack = scratch + ((bfloats + 15) & ~(size_t)15);
    return SF_OK;
}

/* C = A B + bias rows (bias may be NULL; neither operand transposed) for many A and C with
   the same B (k x n): sf__gemm_prepare once, then sf__gemm_apply for each A. When B is one
   block of the product (k <= SF__KC_MAX, n <= SF__NC, not a thin depth) it is packed once, and
   nothing else may take the context's scratch until the last apply; otherwise every apply is
   an sf_sgemm. FeaStConv applies W2 and W2^T block by block: packing them again for every
   block cost more than the blocks save. */
static sf_result sf__gemm_prepare(sf_context *ctx, sf__gemm_job *g, int n, int k, const float *b, int ldb, const float *bias)
{
    memset(g, 0, sizeof *g);
    g->n = n; g->k = k; g->b = b; g->ldb = ldb; g->alpha = 1.0f; g->bias = bias;
    g->nc = n; g->kc = k; g->first = 1;
    if (k > SF__KC_MAX || n > SF__NC || k <= SF__THIN) return SF_OK;
    if (sf__gemm_scratch(ctx, g, n, k) != SF_OK) return SF_ERR_NOMEM;
    sf_parallel_run(ctx, (g->kc + SF__PACK_ROWS - 1) / SF__PACK_ROWS, sf__gemm_pack_b, g);
    return SF_OK;
}

static sf_result sf__gemm_apply(sf_context *ctx, sf__gemm_job *g, int m, const float *a, int lda, float *c, int ldc)
{
    int i, j;
    if (g->bpack) {
        g->a = a; g->lda = lda; g->m = m; g->c = c; g->ldc = ldc;
        sf__gemm_rows(ctx, g);
        return SF_OK;
    }
    if (sf_sgemm(ctx, 0, 0, m, g->n, g->k, 1.0f, a, lda, g->b, g->ldb, 0.0f, c, ldc) != SF_OK) return ctx->result;
    if (g->bias)
        for (i = 0; i < m; i++)
            for (j = 0; j < g->n; j++) c[(size_t)i * ldc + j] += g->bias[j];
    return SF_OK;
}

SFDEF sf_result sf_sgemm(sf_context *ctx, int trans_a, int trans_b, int m, int n, int k,
                         float alpha, const float *a, int lda, const float *b, int ldb,
                         float beta, float *c, int ldc)
{
    sf__gemm_job g;
    int i, j;
    if (m < 0 || n < 0 || k < 0) return sf_error(ctx, SF_ERR_INVALID, "sf_sgemm: negative size");
    if (m == 0 || n == 0) return SF_OK;
    if (ldc < n || lda < (trans_a ? m : k) || ldb < (trans_b ? k : n))
        return sf_error(ctx, SF_ERR_INVALID, "sf_sgemm: leading dimension too small");
    if (k == 0 || alpha == 0.0f) {
        for (i = 0; i < m; i++)
            for (j = 0; j < n; j++) c[(size_t)i * ldc + j] = beta == 0.0f ? 0.0f : beta * c[(size_t)i * ldc + j];
        return SF_OK;
    }
    if (m <= SF__THIN || k <= SF__THIN) return sf__gemm_thin(ctx, trans_a, trans_b, m, n, k, alpha, a, lda, b, ldb, beta, c, ldc);
    memset(&g, 0, sizeof g);
    g.trans_a = trans_a; g.trans_b = trans_b; g.m = m; g.n = n; g.k = k;
    g.a = a; g.b = b; g.c = c; g.lda = lda; g.ldb = ldb; g.ldc = ldc; g.alpha = alpha; g.beta = beta;
    if (sf__gemm_scratch(ctx, &g, n, k) != SF_OK) return SF_ERR_NOMEM;
    for (g.jc = 0; g.jc < n; g.jc += SF__NC) {
        g.nc = n - g.jc < SF__NC ? n - g.jc : SF__NC;
        for (g.pc = 0; g.pc < k; g.pc += g.kc) {
            g.kc = k - g.pc <= SF__KC_MAX ? k - g.pc : SF__KC;
            g.first = g.pc == 0;
            sf_parallel_run(ctx, (g.kc + SF__PACK_ROWS - 1) / SF__PACK_ROWS, sf__gemm_pack_b, &g);
            sf__gemm_rows(ctx, &g);
        }
    }
    return SF_OK;
}

static void sf__matmul_backward(sf_tape *t, sf__node *nd)
{
    sf_tensor *a = nd->in[0], *b = nd->in[1], *y = nd->out;
    int ta = nd->i[0], tb = nd->i[1], m = y->shape[0], n = y->shape[1], k = nd->i[2];
    float *ga = sf__grad(t, a), *gb = sf__grad(t, b);
    sf_result r = SF_OK;
    /* C = op(A) op(B): dop(A) = dC op(B)^T, dop(B) = op(A)^T dC, transposed back when stored so */
    if (ga && r == SF_OK) {
        if (!ta) r = sf_sgemm(t->ctx, 0, !tb, m, k, n, 1.0f, y->grad, n, b->data, b->shape[1], 1.0f, ga, k);
        else r = sf_sgemm(t->ctx, tb, 1, k, m, n, 1.0f, b->data, b->shape[1], y->grad, n, 1.0f, ga, m);
    }
    if (gb && r == SF_OK) {
        if (!tb) r = sf_sgemm(t->ctx, !ta, 0, k, n, m, 1.0f, a->data, a->shape[1], y->grad, n, 1.0f, gb, n);
        else r = sf_sgemm(t->ctx, 1, ta, n, k, m, 1.0f, y->grad, n, a->data, a->shape[1], 1.0f, gb, k);
    }
    if (r != SF_OK) sf__fail(t, r, "%s", t->ctx->message);
}

SFDEF sf_tensor *sf_matmul(sf_tape *t, sf_tensor *a, sf_tensor *b, int trans_a, int trans_b)
{
    int m, k, k2, n, shape[2];
    sf_tensor *y;
    sf__node *nd;
    if (!a || !b) return NULL;
    if (a->ndim != 2 || b->ndim != 2) return (sf_tensor *)sf__fail(t, SF_ERR_SHAPE, "sf_matmul: operands must be 2-D");
    m = trans_a ? a->shape[1] : a->shape[0];
    k = trans_a ? a->shape[0] : a->shape[1];
    k2 = trans_b ? b->shape[1] : b->shape[0];
    n = trans_b ? b->shape[0] : b->shape[1];
    if (k != k2) {
        char sa[64], sb[64];
        return (sf_tensor *)sf__fail(t, SF_ERR_SHAPE, "sf_matmul: %s%s x %s%s: inner sizes %d and %d differ",
                                     sf_tensor_shape_str(a, sa, sizeof sa), trans_a ? "^T" : "",
                                     sf_tensor_shape_str(b, sb, sizeof sb), trans_b ? "^T" : "", k, k2);
    }
    shape[0] = m; shape[1] = n;
    y = sf__new(t, 2, shape);
    if (!y) return NULL;
    if (sf_sgemm(t->ctx, trans_a, trans_b, m, n, k, 1.0f, a->data, a->shape[1], b->data, b->shape[1],
                 0.0f, y->data, n) != SF_OK)
        return (sf_tensor *)sf__fail(t, t->ctx->result, "%s", t->ctx->message);
    nd = sf__record(t, y, sf__matmul_backward, a, b, NULL);
    if (nd) { nd->i[0] = trans_a != 0; nd->i[1] = trans_b != 0; nd->i[2] = k; }
    return t->error ? NULL : y;
}

/* --- reductions ------------------------------------------------------------------------------- */
/* Views x as (outer, len, inner) around axis. */
static int sf__axis_split(sf_tape *t, const sf_tensor *x, int axis, const char *who, size_t *outer,
                          size_t *len, size_t *inner)
{
    int i;
    if (axis < 0) axis += x->ndim;
    if (axis < 0 || axis >= x->ndim) {
        sf__fail(t, SF_ERR_RANGE, "%s: axis out of range for a %d-D tensor", who, x->ndim);
        return -1;
    }
    *outer = 1; *inner = 1;
    for (i = 0; i < axis; i++) *outer *= (size_t)x->shape[i];
    for (i = axis + 1; i < x->ndim; i++) *inner *= (size_t)x->shape[i];
    *len = (size_t)x->shape[axis];
    return axis;
}

static void sf__sum_backward(sf_tape *t, sf__node *nd)
{
    sf_tensor *x = nd->in[0];
    float *gx = sf__grad(t, x), g = nd->out->grad[0] * nd->f[0];
    size_t i;
    if (gx) for (i = 0; i < x->size; i++) gx[i] += g;
}

static sf_tensor *sf__sum_all(sf_tape *t, sf_tensor *x, int mean)
{
    sf_tensor *y;
    sf__node *nd;
    double s = 0;
    size_t i;
    if (!x) return NULL;
    y = sf__new(t, 0, NULL);
    if (!y) return NULL;
    for (i = 0; i < x->size; i++) s += x->data[i];
    if (mean) s = x->size ? s / (double)x->size : 0.0;
    y->data[0] = (float)s;
    nd = sf__record(t, y, sf__sum_backward, x, NULL, NULL);
    if (nd) nd->f[0] = mean ? (x->size ? 1.0f / (float)x->size : 0.0f) : 1.0f;
    return t->error ? NULL : y;
}

SFDEF sf_tensor *sf_sum(sf_tape *t, sf_tensor *x) { return sf__sum_all(t, x, 0); }
SFDEF sf_tensor *sf_mean(sf_tape *t, sf_tensor *x) { return sf__sum_all(t, x, 1); }

static void sf__sum_axis_backward(sf_tape *t, sf__node *nd)
{
    sf_tensor *x = nd->in[0];
    float *gx = sf__grad(t, x), f = nd->f[0];
    const float *dy = nd->out->grad;
    size_t outer, len, inner, o, l, j;
    if (!gx) return;
    sf__axis_split(t, x, nd->i[0], "sum_axis", &outer, &len, &inner);
    for (o = 0; o < outer; o++)
        for (l = 0; l < len; l++)
            for (j = 0; j < inner; j++) gx[(o * len + l) * inner + j] += dy[o * inner + j] * f;
}

static sf_tensor *sf__sum_axis(sf_tape *t, sf_tensor *x, int axis, int mean, const char *who)
{
    int shape[SF_MAX_DIMS], i, nd_out = 0;
    size_t outer, len, inner, o, l, j;
    sf_tensor *y;
    sf__node *nd;
    float f;
    if (!x) return NULL;
    axis = sf__axis_split(t, x, axis, who, &outer, &len, &inner);
    if (axis < 0) return NULL;
    for (i = 0; i < x->ndim; i++)
        if (i != axis) shape[nd_out++] = x->shape[i];
    y = sf__new(t, nd_out, shape);
    if (!y) return NULL;
    f = mean ? (len ? 1.0f / (float)len : 0.0f) : 1.0f;
    for (o = 0; o < outer; o++) {
        float *py = y->data + o * inner;
        for (j = 0; j < inner; j++) py[j] = 0.0f;
        for (l = 0; l < len; l++) {
            const float *px = x->data + (o * len + l) * inner;
            for (j = 0; j < inner; j++) py[j] += px[j];
        }
        for (j = 0; j < inner; j++) py[j] *= f;
    }
    nd = sf__record(t, y, sf__sum_axis_backward, x, NULL, NULL);
    if (nd) { nd->i[0] = axis; nd->f[0] = f; }
    return t->error ? NULL : y;
}

SFDEF sf_tensor *sf_sum_axis(sf_tape *t, sf_tensor *x, int axis) { return sf__sum_axis(t, x, axis, 0, "sf_sum_axis"); }
SFDEF sf_tensor *sf_mean_axis(sf_tape *t, sf_tensor *x, int axis) { return sf__sum_axis(t, x, axis, 1, "sf_mean_axis"); }

/* --- shape ops -------------------------------------------------------------------------------- */
static void sf__accumulate_backward(sf_tape *t, sf__node *nd)
{
    /* reshape: same values, other shape */
    float *gx = sf__grad(t, nd->in[0]);
    const float *dy = nd->out->grad;
    size_t i;
    if (gx) for (i = 0; i < nd->out->size; i++) gx[i] += dy[i];
}

SFDEF sf_tensor *sf_reshape(sf_tape *t, sf_tensor *x, int ndim, const int *shape)
{
    int s[SF_MAX_DIMS], i, infer = -1;
    size_t known = 1;
    sf_tensor *y;
    if (!x) return NULL;
    if (ndim < 0 || ndim > SF_MAX_DIMS || (ndim && !shape))
        return (sf_tensor *)sf__fail(t, SF_ERR_SHAPE, "sf_reshape: bad rank %d", ndim);
    for (i = 0; i < ndim; i++) {
        s[i] = shape[i];
        if (s[i] == -1 && infer < 0) infer = i;
        else if (s[i] < 0) return (sf_tensor *)sf__fail(t, SF_ERR_SHAPE, "sf_reshape: bad dimension %d", s[i]);
        else known *= (size_t)s[i];
    }
    if (infer >= 0) {
        if (known == 0 || x->size % known) return (sf_tensor *)sf__fail(t, SF_ERR_SHAPE, "sf_reshape: cannot infer dimension");
        s[infer] = (int)(x->size / known);
        known *= (size_t)s[infer];
    }
    if (known != x->size) {
        char sx[64];
        return (sf_tensor *)sf__fail(t, SF_ERR_SHAPE, "sf_reshape: %s has %lu values, the new shape %lu",
                                     sf_tensor_shape_str(x, sx, sizeof sx), (unsigned long)x->size, (unsigned long)known);
    }
    y = (sf_tensor *)sf__talloc(t, 1, sizeof *y);
    if (!y) return NULL;
    memset(y, 0, sizeof *y);
    y->data = x->data; /* a view: no op writes into its inputs */
    y->ndim = ndim;
    for (i = 0; i < ndim; i++) y->shape[i] = s[i];
    y->size = x->size;
    sf__record(t, y, sf__accumulate_backward, x, NULL, NULL);
    return t->error ? NULL : y;
}

static void sf__transpose_into(const float *x, float *y, int m, int n, int accumulate)
{
    /* y (n, m) = x (m, n)^T, in 32 x 32 tiles to stay in cache */
    int i0, j0, i, j;
    for (i0 = 0; i0 < m; i0 += 32)
        for (j0 = 0; j0 < n; j0 += 32) {
            int i1 = i0 + 32 < m ? i0 + 32 : m, j1 = j0 + 32 < n ? j0 + 32 : n;
            for (i = i0; i < i1; i++)
                for (j = j0; j < j1; j++) {
                    if (accumulate) y[(size_t)j * m + i] += x[(size_t)i * n + j];
                    else y[(size_t)j * m + i] = x[(size_t)i * n + j];
                }
        }
}

static void sf__transpose_backward(sf_tape *t, sf__node *nd)
{
    float *gx = sf__grad(t, nd->in[0]);
    if (gx) sf__transpose_into(nd->out->grad, gx, nd->out->shape[0], nd->out->shape[1], 1);
}

SFDEF sf_tensor *sf_transpose(sf_tape *t, sf_tensor *x)
{
    int shape[2];
    sf_tensor *y;
    if (!x) return NULL;
    if (x->ndim != 2) return (sf_tensor *)sf__fail(t, SF_ERR_SHAPE, "sf_transpose: needs a 2-D tensor, got %d-D", x->ndim);
    shape[0] = x->shape[1]; shape[1] = x->shape[0];
    y = sf__new(t, 2, shape);
    if (!y) return NULL;
    sf__transpose_into(x->data, y->data, x->shape[0], x->shape[1], 0);
    sf__record(t, y, sf__transpose_backward, x, NULL, NULL);
    return t->error ? NULL : y;
}

/* Copies the (outer, len, inner) block of src into dst's (outer, dlen, inner) at offset, or the
   other way round (gather = 1), accumulating when asked. Serves concat, slice and both backwards. */
static void sf__block_copy(float *dst, const float *src, size_t outer, size_t len, size_t inner,
                           size_t big_len, size_t offset, int into_big, int accumulate)
{
    size_t o, j, row = len * inner;
    for (o = 0; o < outer; o++) {
        float *d;
        const float *s;
        if (into_big) { d = dst + (o * big_len + offset) * inner; s = src + o * row; }
        else { d = dst + o * row; s = src + (o * big_len + offset) * inner; }
        if (accumulate) for (j = 0; j < row; j++) d[j] += s[j];
        else memcpy(d, s, row * sizeof(float));
    }
}

static void sf__concat_backward(sf_tape *t, sf__node *nd)
{
    sf_tensor **xs = (sf_tensor **)nd->aux, *y = nd->out;
    int n = nd->i[1], axis = nd->i[0], i;
    size_t outer, len, inner, offset = 0;
    sf__axis_split(t, y, axis, "concat", &outer, &len, &inner);
    for (i = 0; i < n; i++) {
        float *g = sf__grad(t, xs[i]);
        size_t li = (size_t)xs[i]->shape[axis];
        if (g) sf__block_copy(g, y->grad, outer, li, inner, len, offset, 0, 1);
        offset += li;
    }
}

SFDEF sf_tensor *sf_concat(sf_tape *t, sf_tensor **xs, int n, int axis)
{
    int shape[SF_MAX_DIMS], i, d, any_grad = 0;
    size_t outer, len, inner, offset = 0;
    sf_tensor *y, **saved;
    sf__node *nd;
    if (!xs || n < 1) return (sf_tensor *)sf__fail(t, SF_ERR_INVALID, "sf_concat: no inputs");
    for (i = 0; i < n; i++)
        if (!xs[i]) return NULL;
    if (axis < 0) axis += xs[0]->ndim;
    if (axis < 0 || axis >= xs[0]->ndim) return (sf_tensor *)sf__fail(t, SF_ERR_RANGE, "sf_concat: axis out of range");
    memcpy(shape, xs[0]->shape, sizeof shape);
    shape[axis] = 0;
    for (i = 0; i < n; i++) {
        if (xs[i]->ndim != xs[0]->ndim) return (sf_tensor *)sf__fail(t, SF_ERR_SHAPE, "sf_concat: input %d has another rank", i);
        for (d = 0; d < xs[0]->ndim; d++)
            if (d != axis && xs[i]->shape[d] != xs[0]->shape[d]) {
                char s0[64], si[64];
                return (sf_tensor *)sf__fail(t, SF_ERR_SHAPE, "sf_concat: %s and %s differ outside axis %d",
                                             sf_tensor_shape_str(xs[0], s0, sizeof s0), sf_tensor_shape_str(xs[i], si, sizeof si), axis);
            }
        shape[axis] += xs[i]->shape[axis];
        any_grad |= xs[i]->requires_grad;
    }
    y = sf__new(t, xs[0]->ndim, shape);
    if (!y) return NULL;
    sf__axis_split(t, y, axis, "sf_concat", &outer, &len, &inner);
    for (i = 0; i < n; i++) {
        size_t li = (size_t)xs[i]->shape[axis];
        sf__block_copy(y->data, xs[i]->data, outer, li, inner, len, offset, 1, 0);
        offset += li;
    }
    if (!any_grad || t->no_grad) return y;
    saved = (sf_tensor **)sf__talloc(t, (size_t)n, sizeof *saved);
    if (!saved) return NULL;
    memcpy(saved, xs, sizeof *saved * (size_t)n);
    for (i = 0; i < n && !xs[i]->requires_grad; i++) {}
    nd = sf__record(t, y, sf__concat_backward, xs[i], NULL, NULL);
    if (nd) { nd->aux = saved; nd->i[0] = axis; nd->i[1] = n; }
    return t->error ? NULL : y;
}

static void sf__slice_backward(sf_tape *t, sf__node *nd)
{
    sf_tensor *x = nd->in[0];
    float *gx = sf__grad(t, x);
    size_t outer, len, inner;
    if (!gx) return;
    sf__axis_split(t, x, nd->i[0], "slice", &outer, &len, &inner);
    sf__block_copy(gx, nd->out->grad, outer, (size_t)nd->i[2], inner, len, (size_t)nd->i[1], 1, 1);
}

SFDEF sf_tensor *sf_slice(sf_tape *t, sf_tensor *x, int axis, int start, int length)
{
    int shape[SF_MAX_DIMS];
    size_t outer, len, inner;
    sf_tensor *y;
    sf__node *nd;
    if (!x) return NULL;
    axis = sf__axis_split(t, x, axis, "sf_slice", &outer, &len, &inner);
    if (axis < 0) return NULL;
    if (start < 0 || length < 0 || (size_t)start + (size_t)length > len)
        return (sf_tensor *)sf__fail(t, SF_ERR_RANGE, "sf_slice: [%d, %d) outside axis %d of length %lu",
                                     start, start + length, axis, (unsigned long)len);
    memcpy(shape, x->shape, sizeof shape);
    shape[axis] = length;
    y = sf__new(t, x->ndim, shape);
    if (!y) return NULL;
    sf__block_copy(y->data, x->data, outer, (size_t)length, inner, len, (size_t)start, 0, 0);
    nd = sf__record(t, y, sf__slice_backward, x, NULL, NULL);
    if (nd) { nd->i[0] = axis; nd->i[1] = start; nd->i[2] = length; }
    return t->error ? NULL : y;
}

/* --- row ops: gather, scatter-add, segment max / mean ----------------------------------------- */
static size_t sf__row_size(const sf_tensor *x) { return x->ndim ? x->size / (x->shape[0] ? (size_t)x->shape[0] : 1) : 1; }

/* Copies an index array into the arena after checking every entry is in [0, limit). */
static int32_t *sf__copy_indices(sf_tape *t, const int32_t *idx, int n, int limit, const char *who)
{
    int32_t *c;
    int i;
    if (n < 0 || (n > 0 && !idx)) return (int32_t *)sf__fail(t, SF_ERR_INVALID, "%s: bad index array", who);
    for (i = 0; i < n; i++)
        if (idx[i] < 0 || idx[i] >= limit)
            return (int32_t *)sf__fail(t, SF_ERR_RANGE, "%s: index %d at position %d is outside [0, %d)", who, idx[i], i, limit);
    c = sf_tape_ints(t, (size_t)n);
    if (c && n) memcpy(c, idx, sizeof(int32_t) * (size_t)n);
    return c;
}

static sf_tensor *sf__rows_like(sf_tape *t, const sf_tensor *x, int rows)
{
    int shape[SF_MAX_DIMS];
    memcpy(shape, x->shape, sizeof shape);
    shape[0] = rows;
    return sf__new(t, x->ndim, shape);
}

/* dst[map[i]] += src[i] over n rows (map NULL: identity), or dst[i] += src[map[i]] when gather. */
static void sf__rows_add(float *dst, const float *src, const int32_t *map, int n, size_t row, int gather)
{
    int i;
    size_t j;
    for (i = 0; i < n; i++) {
        float *d = dst + (size_t)(gather ? i : map[i]) * row;
        const float *s = src + (size_t)(gather ? map[i] : i) * row;
        for (j = 0; j < row; j++) d[j] += s[j];
    }
}

static void sf__gather_backward(sf_tape *t, sf__node *nd)
{
    float *gx = sf__grad(t, nd->in[0]);
    if (gx) sf__rows_add(gx, nd->out->grad, (const int32_t *)nd->aux, nd->i[0], sf__row_size(nd->in[0]), 0);
}

SFDEF sf_tensor *sf_gather_rows(sf_tape *t, sf_tensor *x, const int32_t *idx, int n_idx)
{
    sf_tensor *y;
    int32_t *ci;
    sf__node *nd;
    size_t row;
    int i;
    if (!x) return NULL;
    if (x->ndim < 1) return (sf_tensor *)sf__fail(t, SF_ERR_SHAPE, "sf_gather_rows: needs at least 1-D");
    ci = sf__copy_indices(t, idx, n_idx, x->shape[0], "sf_gather_rows");
    if (!ci) return NULL;
    y = sf__rows_like(t, x, n_idx);
    if (!y) return NULL;
    row = sf__row_size(x);
    for (i = 0; i < n_idx; i++) memcpy(y->data + (size_t)i * row, x->data + (size_t)ci[i] * row, row * sizeof(float));
    nd = sf__record(t, y, sf__gather_backward, x, NULL, NULL);
    if (nd) { nd->aux = ci; nd->i[0] = n_idx; }
    return t->error ? NULL : y;
}

static void sf__scatter_backward(sf_tape *t, sf__node *nd)
{
    float *gx = sf__grad(t, nd->in[0]);
    if (gx) sf__rows_add(gx, nd->out->grad, (const int32_t *)nd->aux, nd->in[0]->shape[0], sf__row_size(nd->in[0]), 1);
}

SFDEF sf_tensor *sf_scatter_add_rows(sf_tape *t, sf_tensor *x, const int32_t *idx, int n_out)
{
    sf_tensor *y;
    int32_t *ci;
    sf__node *nd;
    if (!x) return NULL;
    if (x->ndim < 1 || n_out < 0) return (sf_tensor *)sf__fail(t, SF_ERR_SHAPE, "sf_scatter_add_rows: bad shape");
    ci = sf__copy_indices(t, idx, x->shape[0], n_out, "sf_scatter_add_rows");
    if (!ci) return NULL;
    y = sf__rows_like(t, x, n_out);
    if (!y) return NULL;
    memset(y->data, 0, y->size * sizeof(float));
    sf__rows_add(y->data, x->data, ci, x->shape[0], sf__row_size(x), 0);
    nd = sf__record(t, y, sf__scatter_backward, x, NULL, NULL);
    if (nd) nd->aux = ci;
    return t->error ? NULL : y;
}

static sf_tensor *sf__pair_max(sf_tape *t, sf_tensor *x, const int32_t *src, const int32_t *dst, int n_pairs, int n_out, const char *who);

SFDEF sf_tensor *sf_segment_max(sf_tape *t, sf_tensor *x, const int32_t *seg, int n_seg)
{
    if (!x) return NULL;
    if (x->ndim < 1) return (sf_tensor *)sf__fail(t, SF_ERR_SHAPE, "sf_segment_max: bad shape");
    return sf__pair_max(t, x, NULL, seg, x->shape[0], n_seg, "sf_segment_max");
}

static void sf__segment_mean_backward(sf_tape *t, sf__node *nd)
{
    float *gx = sf__grad(t, nd->in[0]);
    const int32_t *seg = (const int32_t *)nd->aux;
    const float *inv = (const float *)(seg + nd->in[0]->shape[0]), *dy = nd->out->grad;
    size_t row = sf__row_size(nd->in[0]), j;
    int i;
    if (!gx) return;
    for (i = 0; i < nd->in[0]->shape[0]; i++) {
        float *g = gx + (size_t)i * row, w = inv[seg[i]];
        const float *d = dy + (size_t)seg[i] * row;
        for (j = 0; j < row; j++) g[j] += d[j] * w;
    }
}

SFDEF sf_tensor *sf_segment_mean(sf_tape *t, sf_tensor *x, const int32_t *seg, int n_seg)
{
    sf_tensor *y;
    int32_t *ci;
    float *inv;
    sf__node *nd;
    size_t row, j;
    int i, n;
    if (!x) return NULL;
    if (x->ndim < 1 || n_seg < 0) return (sf_tensor *)sf__fail(t, SF_ERR_SHAPE, "sf_segment_mean: bad shape");
    n = x->shape[0];
    for (i = 0; i < n; i++)
        if (!seg || seg[i] < 0 || seg[i] >= n_seg)
            return (sf_tensor *)sf__fail(t, SF_ERR_RANGE, "sf_segment_mean: segment of row %d is outside [0, %d)", i, n_seg);
    /* indices and the inverse counts in one arena block */
    ci = (int32_t *)sf__talloc(t, (size_t)n + (size_t)n_seg + 1, 4);
    if (!ci) return NULL;
    memcpy(ci, seg, sizeof(int32_t) * (size_t)n);
    inv = (float *)(ci + n);
    y = sf__rows_like(t, x, n_seg);
    if (!y) return NULL;
    memset(y->data, 0, y->size * sizeof(float));
    for (i = 0; i < n_seg; i++) inv[i] = 0.0f;
    for (i = 0; i < n; i++) inv[ci[i]] += 1.0f;
    for (i = 0; i < n_seg; i++) inv[i] = inv[i] > 0 ? 1.0f / inv[i] : 0.0f;
    row = sf__row_size(x);
    sf__rows_add(y->data, x->data, ci, n, row, 0);
    for (i = 0; i < n_seg; i++)
        for (j = 0; j < row; j++) y->data[(size_t)i * row + j] *= inv[i];
    nd = sf__record(t, y, sf__segment_mean_backward, x, NULL, NULL);
    if (nd) nd->aux = ci;
    return t->error ? NULL : y;
}

/* ============================================================================================== */
/* === layers: linear, activations, softmax, losses ============================================= */
/* ============================================================================================== */

static void sf__linear_backward(sf_tape *t, sf__node *nd)
{
    sf_tensor *x = nd->in[0], *w = nd->in[1], *b = nd->in[2], *y = nd->out;
    int rows = (int)(x->size / (size_t)w->shape[1]), in = w->shape[1], out = w->shape[0];
    int gw_fresh;
    float *gx = sf__grad(t, x), *gw = sf__grad_w(t, w, &gw_fresh), *gb = sf__grad(t, b);
    const float *dy = y->grad;
    sf_result r = SF_OK;
    if (gx) r = sf_sgemm(t->ctx, 0, 0, rows, in, out, 1.0f, dy, out, w->data, in, 1.0f, gx, in);      /* dx += dy W */
    if (gw && r == SF_OK)   /* dW += dy^T x, or = when the buffer is fresh */
        r = sf_sgemm(t->ctx, 1, 0, out, in, rows, 1.0f, dy, out, x->data, in, gw_fresh ? 0.0f : 1.0f, gw, in);
    if (gb) sf__add_row_sums(gb, dy, rows, out);
    if (r != SF_OK) sf__fail(t, r, "%s", t->ctx->message);
}

SFDEF sf_tensor *sf_linear(sf_tape *t, sf_tensor *x, sf_tensor *w, sf_tensor *b)
{
    int shape[SF_MAX_DIMS], rows, in, out, i;
    sf_tensor *y;
    if (!x || !w) return NULL;
    if (w->ndim != 2 || x->ndim < 1 || x->shape[x->ndim - 1] != w->shape[1] ||
        (b && (b->size != (size_t)w->shape[0]))) {
        char sx[64], sw[64];
        return (sf_tensor *)sf__fail(t, SF_ERR_SHAPE, "sf_linear: input %s does not fit weight %s (out, in)%s",
                                     sf_tensor_shape_str(x, sx, sizeof sx), sf_tensor_shape_str(w, sw, sizeof sw),
                                     b && b->size != (size_t)w->shape[0] ? " or the bias" : "");
    }
    in = w->shape[1]; out = w->shape[0];
    rows = in ? (int)(x->size / (size_t)in) : 0;
    memcpy(shape, x->shape, sizeof shape);
    shape[x->ndim - 1] = out;
    y = sf__new(t, x->ndim, shape);
    if (!y) return NULL;
    if (sf_sgemm(t->ctx, 0, 1, rows, out, in, 1.0f, x->data, in, w->data, in, 0.0f, y->data, out) != SF_OK)
        return (sf_tensor *)sf__fail(t, t->ctx->result, "%s", t->ctx->message);
    if (b)
        for (i = 0; i < rows; i++) {
            float *py = y->data + (size_t)i * out;
            int j;
            for (j = 0; j < out; j++) py[j] += b->data[j];
        }
    sf__record(t, y, sf__linear_backward, x, w, b);
    return t->error ? NULL : y;
}

SFDEF sf_tensor *sf_relu(sf_tape *t, sf_tensor *x) { return sf__unary(t, x, SF__RELU, 0.0f); }
SFDEF sf_tensor *sf_leaky_relu(sf_tape *t, sf_tensor *x, float slope) { return sf__unary(t, x, SF__LEAKY, slope); }
SFDEF sf_tensor *sf_elu(sf_tape *t, sf_tensor *x, float alpha) { return sf__unary(t, x, SF__ELU, alpha); }
SFDEF sf_tensor *sf_tanh(sf_tape *t, sf_tensor *x) { return sf__unary(t, x, SF__TANH, 0.0f); }
SFDEF sf_tensor *sf_sigmoid(sf_tape *t, sf_tensor *x) { return sf__unary(t, x, SF__SIGMOID, 0.0f); }
SFDEF sf_tensor *sf_exp(sf_tape *t, sf_tensor *x) { return sf__unary(t, x, SF__EXP, 0.0f); }
SFDEF sf_tensor *sf_log(sf_tape *t, sf_tensor *x) { return sf__unary(t, x, SF__LOG, 0.0f); }
SFDEF sf_tensor *sf_sqrt(sf_tape *t, sf_tensor *x) { return sf__unary(t, x, SF__SQRT, 0.0f); }
SFDEF sf_tensor *sf_square(sf_tape *t, sf_tensor *x) { return sf__unary(t, x, SF__SQUARE, 0.0f); }

/* softmax / log_softmax over axis of (outer, len, inner); i[1] = 1 for log_softmax. */
static void sf__softmax_backward(sf_tape *t, sf__node *nd)
{
    sf_tensor *x = nd->in[0], *y = nd->out;
    float *gx = sf__grad(t, x), inv_t = nd->f[0];
    int is_log = nd->i[1];
    size_t outer, len, inner, o, l, j;
    if (!gx) return;
    sf__axis_split(t, x, nd->i[0], "softmax", &outer, &len, &inner);
    for (o = 0; o < outer; o++)
        for (j = 0; j < inner; j++) {
            const float *py = y->data + o * len * inner + j, *pd = y->grad + o * len * inner + j;
            float *pg = gx + o * len * inner + j;
            double s = 0;
            if (is_log) {
                /* dx = (dy - softmax * sum(dy)) / T */
                for (l = 0; l < len; l++) s += pd[l * inner];
                for (l = 0; l < len; l++) pg[l * inner] += (pd[l * inner] - expf(py[l * inner]) * (float)s) * inv_t;
            } else {
                /* dx = y * (dy - sum(dy * y)) / T */
                for (l = 0; l < len; l++) s += (double)pd[l * inner] * py[l * inner];
                for (l = 0; l < len; l++) pg[l * inner] += py[l * inner] * (pd[l * inner] - (float)s) * inv_t;
            }
        }
}

static sf_tensor *sf__softmax(sf_tape *t, sf_tensor *x, int axis, float temperature, int is_log, const char *who)
{
    sf_tensor *y;
    sf__node *nd;
    size_t outer, len, inner, o, l, j;
    float inv_t;
    if (!x) return NULL;
    if (temperature == 0.0f) temperature = 1.0f;
    if (!(temperature > 0.0f) || temperature > FLT_MAX)
        return (sf_tensor *)sf__fail(t, SF_ERR_RANGE, "%s: temperature must be positive and finite", who);
    inv_t = 1.0f / temperature;
    axis = sf__axis_split(t, x, axis, who, &outer, &len, &inner);
    if (axis < 0) return NULL;
    y = sf__new_like(t, x);
    if (!y) return NULL;
    for (o = 0; o < outer; o++)
        for (j = 0; j < inner; j++) {
            const float *px = x->data + o * len * inner + j;
            float *py = y->data + o * len * inner + j, mx = -FLT_MAX;
            double s = 0;
            for (l = 0; l < len; l++) if (px[l * inner] > mx) mx = px[l * inner];
            for (l = 0; l < len; l++) {
                float z = (px[l * inner] - mx) * inv_t;
                py[l * inner] = is_log ? z : expf(z);
                s += expf(z);
            }
            if (is_log) { float ls = (float)log(s); for (l = 0; l < len; l++) py[l * inner] -= ls; }
            else { float is = (float)(1.0 / s); for (l = 0; l < len; l++) py[l * inner] *= is; }
        }
    nd = sf__record(t, y, sf__softmax_backward, x, NULL, NULL);
    if (nd) { nd->i[0] = axis; nd->i[1] = is_log; nd->f[0] = inv_t; }
    return t->error ? NULL : y;
}

SFDEF sf_tensor *sf_softmax(sf_tape *t, sf_tensor *x, int axis, float temperature)
{ return sf__softmax(t, x, axis, temperature, 0, "sf_softmax"); }
SFDEF sf_tensor *sf_log_softmax(sf_tape *t, sf_tensor *x, int axis, float temperature)
{ return sf__softmax(t, x, axis, temperature, 1, "sf_log_softmax"); }

static void sf__l2n_backward(sf_tape *t, sf__node *nd)
{
    sf_tensor *x = nd->in[0], *y = nd->out;
    float *gx = sf__grad(t, x), eps = nd->f[0];
    const float *norms = (const float *)nd->aux;
    size_t d = x->ndim ? (size_t)x->shape[x->ndim - 1] : 1, rows = d ? x->size / d : 0, r, j;
    if (!gx) return;
    for (r = 0; r < rows; r++) {
        const float *py = y->data + r * d, *pd = y->grad + r * d;
        float *pg = gx + r * d;
        if (norms[r] > eps) {
            /* y = x / |x|: dx = (dy - y (y . dy)) / |x| */
            double s = 0;
            float inv = 1.0f / norms[r];
            for (j = 0; j < d; j++) s += (double)py[j] * pd[j];
            for (j = 0; j < d; j++) pg[j] += (pd[j] - py[j] * (float)s) * inv;
        } else {
            for (j = 0; j < d; j++) pg[j] += pd[j] / eps;
        }
    }
}

SFDEF sf_tensor *sf_l2_normalize_rows(sf_tape *t, sf_tensor *x, float eps)
{
    sf_tensor *y;
    sf__node *nd;
    float *norms;
    size_t d, rows, r, j;
    if (!x) return NULL;
    if (eps == 0.0f) eps = 1e-12f;
    d = x->ndim ? (size_t)x->shape[x->ndim - 1] : 1;
    rows = d ? x->size / d : 0;
    y = sf__new_like(t, x);
    norms = (float *)sf__talloc(t, rows ? rows : 1, sizeof(float));
    if (!y || !norms) return NULL;
    for (r = 0; r < rows; r++) {
        const float *px = x->data + r * d;
        double s = 0;
        float den;
        for (j = 0; j < d; j++) s += (double)px[j] * px[j];
        norms[r] = (float)sqrt(s);
        den = norms[r] > eps ? norms[r] : eps;
        for (j = 0; j < d; j++) y->data[r * d + j] = px[j] / den;
    }
    nd = sf__record(t, y, sf__l2n_backward, x, NULL, NULL);
    if (nd) { nd->aux = norms; nd->f[0] = eps; }
    return t->error ? NULL : y;
}

static sf_tensor *sf__check_same(sf_tape *t, sf_tensor *a, sf_tensor *b, const char *who)
{
    if (!a || !b) return NULL;
    if (!sf_tensor_same_shape(a, b)) {
        char sa[64], sb[64];
        return (sf_tensor *)sf__fail(t, SF_ERR_SHAPE, "%s: shapes %s and %s differ", who,
                                     sf_tensor_shape_str(a, sa, sizeof sa), sf_tensor_shape_str(b, sb, sizeof sb));
    }
    return a;
}

static void sf__mse_backward(sf_tape *t, sf__node *nd)
{
    sf_tensor *a = nd->in[0], *b = nd->in[1];
    float *ga = sf__grad(t, a), *gb = sf__grad(t, b), g = nd->out->grad[0] * nd->f[0];
    size_t i;
    for (i = 0; i < a->size; i++) {
        float d = 2.0f * g * (a->data[i] - b->data[i]);
        if (ga) ga[i] += d;
        if (gb) gb[i] -= d;
    }
}

SFDEF sf_tensor *sf_mse(sf_tape *t, sf_tensor *a, sf_tensor *b)
{
    sf_tensor *y;
    sf__node *nd;
    double s = 0;
    size_t i;
    if (!sf__check_same(t, a, b, "sf_mse")) return NULL;
    y = sf__new(t, 0, NULL);
    if (!y) return NULL;
    for (i = 0; i < a->size; i++) { double d = (double)a->data[i] - b->data[i]; s += d * d; }
    y->data[0] = a->size ? (float)(s / (double)a->size) : 0.0f;
    nd = sf__record(t, y, sf__mse_backward, a, b, NULL);
    if (nd) nd->f[0] = a->size ? 1.0f / (float)a->size : 0.0f;
    return t->error ? NULL : y;
}

static void sf__bce_backward(sf_tape *t, sf__node *nd)
{
    sf_tensor *x = nd->in[0], *z = nd->in[1];
    float *gx = sf__grad(t, x), *gz = sf__grad(t, z), g = nd->out->grad[0] * nd->f[0];
    size_t i;
    for (i = 0; i < x->size; i++) {
        if (gx) gx[i] += g * (sf__sigmoidf(x->data[i]) - z->data[i]);
        if (gz) gz[i] -= g * x->data[i];
    }
}

SFDEF sf_tensor *sf_bce_with_logits(sf_tape *t, sf_tensor *x, sf_tensor *z)
{
    sf_tensor *y;
    sf__node *nd;
    double s = 0;
    size_t i;
    if (!sf__check_same(t, x, z, "sf_bce_with_logits")) return NULL;
    y = sf__new(t, 0, NULL);
    if (!y) return NULL;
    for (i = 0; i < x->size; i++) {
        /* max(x, 0) - x z + log(1 + exp(-|x|)): no overflow for any x */
        double xv = x->data[i];
        s += (xv > 0 ? xv : 0) - xv * z->data[i] + log1p(exp(-fabs(xv)));
    }
    y->data[0] = x->size ? (float)(s / (double)x->size) : 0.0f;
    nd = sf__record(t, y, sf__bce_backward, x, z, NULL);
    if (nd) nd->f[0] = x->size ? 1.0f / (float)x->size : 0.0f;
    return t->error ? NULL : y;
}

/* ============================================================================================== */
/* === layers: conv3d, pooling, unpooling, batchnorm ============================================ */
/* ============================================================================================== */

/* --- convolution engine ----------------------------------------------------------------------
   One engine serves conv3d and the fused upconvolution. A "class" is a set of output voxels
   that share their taps: for conv3d all voxels (one class, every tap), for the upconvolution
   the 8 parity classes. A class computes on a grid q (the output grid, or the coarse input grid)
   and writes voxel q * step + r; tap j of axis a reads input q_a + off[a][j]. Columns run over
   (sample, q) flattened; they are processed in blocks whose im2col matrix (rows: (ci, taps))
   stays in cache, and the block's products are sf_sgemm calls. */
typedef struct sf__conv_class {
    int ntap[3], tap[3][SF_CONV3D_MAX_KERNEL], off[3][SF_CONV3D_MAX_KERNEL];
    int r[3];
    int taps, rows;              /* taps per input channel, rows of the im2col matrix (cin * taps) */
} sf__conv_class;

typedef struct sf__conv {
    int n, cin, cout, k, up, step;
    int in[3], out[3], q[3];
    size_t in_vol, out_vol, q_vol;
    sf__conv_class cls[8];
    int n_cls;
    /* the current block */
    const sf__conv_class *cl;
    const float *x;              /* (N, Cin, in) */
    float *col;                  /* (rows, np) */
    float *dx;                   /* (N, Cin, in), col2im target */
    size_t p0;
    int np, n_tasks;
} sf__conv;

static void sf__conv_setup(sf__conv *cv, const sf_tensor *x, const sf_tensor *w, int up)
{
    int a, j, r;
    memset(cv, 0, sizeof *cv);
    cv->n = x->shape[0]; cv->cin = x->shape[1]; cv->cout = w->shape[0]; cv->k = w->shape[2];
    cv->up = up; cv->step = up ? 2 : 1;
    for (a = 0; a < 3; a++) {
        cv->in[a] = x->shape[2 + a];
        cv->out[a] = cv->in[a] * cv->step;
        cv->q[a] = cv->in[a];
    }
    cv->in_vol = (size_t)cv->in[0] * cv->in[1] * cv->in[2];
    cv->out_vol = (size_t)cv->out[0] * cv->out[1] * cv->out[2];
    cv->q_vol = cv->in_vol;
    cv->n_cls = up ? 8 : 1;
    for (r = 0; r < cv->n_cls; r++) {
        sf__conv_class *cl = &cv->cls[r];
        int pad = cv->k / 2;
        cl->r[0] = (r >> 2) & 1; cl->r[1] = (r >> 1) & 1; cl->r[2] = r & 1;
        for (a = 0; a < 3; a++)
            for (j = 0; j < cv->k; j++) {
                if (!up) { cl->tap[a][cl->ntap[a]] = j; cl->off[a][cl->ntap[a]++] = j - pad; continue; }
                /* unpooled voxel 2q + r + j - pad holds x[q + (r + j - pad) / 2] when even */
                if (((cl->r[a] + j - pad) & 1) == 0) {
                    cl->tap[a][cl->ntap[a]] = j;
                    cl->off[a][cl->ntap[a]++] = (cl->r[a] + j - pad) / 2;
                }
            }
        cl->taps = cl->ntap[0] * cl->ntap[1] * cl->ntap[2];
        cl->rows = cv->cin * cl->taps;
    }
}

/* Columns per block: the im2col block near 2 MB, whole rows of q when it fits, at least 32. */
static int sf__conv_block_cols(const sf__conv *cv, int rows)
{
    size_t cols = ((size_t)1 << 19) / (size_t)(rows > 0 ? rows : 1), total = (size_t)cv->n * cv->q_vol;
    if (cols < 256) cols = 256;
    if (cols > total) cols = total;
    if (cols > (size_t)cv->q[2] && cols < total) cols -= cols % (size_t)cv->q[2];
    return (int)cols;
}

/* Decodes a row of the im2col matrix into its channel and input offsets. */
static void sf__conv_row(const sf__conv_class *cl, int row, int *ci, int off[3])
{
    int tap = row % cl->taps, jd = tap / (cl->ntap[1] * cl->ntap[2]), jh = (tap / cl->ntap[2]) % cl->ntap[1];
    int jw = tap % cl->ntap[2];
    *ci = row / cl->taps;
    off[0] = cl->off[0][jd]; off[1] = cl->off[1][jh]; off[2] = cl->off[2][jw];
}

/* Calls fn(cv, sample, channel plane offset, qw0, len, input line or NULL, dst) for each run of
   one row of the block along w; the helper for im2col and col2im. */
#define SF__CONV_FOR_RUNS(cv, row, BODY)                                                              \
    {                                                                                                 \
        int ci_, off_[3];                                                                             \
        size_t p_ = (cv)->p0, pend_ = (cv)->p0 + (size_t)(cv)->np, pos_ = 0;                          \
        sf__conv_row((cv)->cl, row, &ci_, off_);                                                      \
        while (p_ < pend_) {                                                                          \
            size_t n_ = p_ / (cv)->q_vol, s_ = p_ % (cv)->q_vol;                                      \
            int qw_ = (int)(s_ % (size_t)(cv)->q[2]), qh_ = (int)((s_ / (size_t)(cv)->q[2]) % (size_t)(cv)->q[1]); \
            int qd_ = (int)(s_ / ((size_t)(cv)->q[2] * (size_t)(cv)->q[1]));                         \
            int len = (cv)->q[2] - qw_, id_ = qd_ + off_[0], ih_ = qh_ + off_[1], lo, hi;             \
            size_t line_ = 0;                                                                         \
            int inside_ = id_ >= 0 && id_ < (cv)->in[0] && ih_ >= 0 && ih_ < (cv)->in[1];             \
            if ((size_t)len > pend_ - p_) len = (int)(pend_ - p_);                                    \
            /* input w = qw + j + off for j in [0, len): valid j in [lo, hi) */                    \
            lo = -(qw_ + off_[2]); if (lo < 0) lo = 0;                                                \
            hi = (cv)->in[2] - (qw_ + off_[2]); if (hi > len) hi = len;                               \
            if (!inside_ || hi < lo) hi = lo = 0;                                                     \
            /* line_: the input value that column lo reads (used only when hi > lo) */                \
            line_ = ((n_ * (size_t)(cv)->cin + (size_t)ci_) * (size_t)(cv)->in[0] + (size_t)(inside_ ? id_ : 0)) * \
                    (size_t)(cv)->in[1] + (size_t)(inside_ ? ih_ : 0);                                \
            line_ = line_ * (size_t)(cv)->in[2] + (hi > lo ? (size_t)(qw_ + off_[2] + lo) : 0);       \
            BODY                                                                                      \
            pos_ += (size_t)len;                                                                      \
            p_ += (size_t)len;                                                                        \
        }                                                                                             \
    }

static void sf__im2col_task(void *arg, int task)
{
    const sf__conv *cv = (const sf__conv *)arg;
    int rows = cv->cl->rows, r0 = (int)((long long)rows * task / cv->n_tasks), r1 = (int)((long long)rows * (task + 1) / cv->n_tasks), row;
    for (row = r0; row < r1; row++) {
        float *dst = cv->col + (size_t)row * (size_t)cv->np;
        SF__CONV_FOR_RUNS(cv, row, {
            float *d = dst + pos_;
            int j;
            for (j = 0; j < lo; j++) d[j] = 0.0f;
            if (hi > lo) memcpy(d + lo, cv->x + line_, sizeof(float) * (size_t)(hi - lo));
            for (j = hi > lo ? hi : lo; j < len; j++) d[j] = 0.0f;
        })
    }
}

/* col2im: task = a range of input channels, so each dx value has one writer and a fixed order */
static void sf__col2im_task(void *arg, int task)
{
    const sf__conv *cv = (const sf__conv *)arg;
    int c0 = (int)((long long)cv->cin * task / cv->n_tasks), c1 = (int)((long long)cv->cin * (task + 1) / cv->n_tasks);
    int row, taps = cv->cl->taps;
    for (row = c0 * taps; row < c1 * taps; row++) {
        const float *src = cv->col + (size_t)row * (size_t)cv->np;
        SF__CONV_FOR_RUNS(cv, row, {
            const float *s = src + pos_ + lo;
            float *d = cv->dx + line_;
            int j;
            for (j = 0; j < hi - lo; j++) d[j] += s[j];
        })
    }
}

static void sf__conv_im2col(sf_context *ctx, sf__conv *cv, sf_task_fn fn, int units)
{
    cv->n_tasks = ctx->parallel_for ? (units < 32 ? units : 32) : 1;
    if (cv->n_tasks < 1) cv->n_tasks = 1;
    sf_parallel_run(ctx, cv->n_tasks, fn, cv);
}

/* The weights of a class as a (Cout, rows) matrix; conv3d's single class is w itself. */
static void sf__conv_class_weights(const sf__conv *cv, const sf__conv_class *cl, float *w, float *wc, int add_back)
{
    int co, ci, jd, jh, jw, k = cv->k;
    size_t kk = (size_t)k * k * k;
    for (co = 0; co < cv->cout; co++)
        for (ci = 0; ci < cv->cin; ci++) {
            float *wk = w + ((size_t)co * cv->cin + ci) * kk;
            float *dst = wc + (size_t)co * cl->rows + (size_t)ci * cl->taps;
            for (jd = 0; jd < cl->ntap[0]; jd++)
                for (jh = 0; jh < cl->ntap[1]; jh++)
                    for (jw = 0; jw < cl->ntap[2]; jw++) {
                        size_t src = ((size_t)cl->tap[0][jd] * k + cl->tap[1][jh]) * k + cl->tap[2][jw];
                        if (add_back) wk[src] += *dst++;
                        else *dst++ = wk[src];
                    }
        }
}

/* Output voxel of column p (sample n, class grid position) as an offset into (N, C, out) with
   channel 0; the stride between channels is out_vol. */
static size_t sf__conv_out_index(const sf__conv *cv, const sf__conv_class *cl, size_t p)
{
    size_t n = p / cv->q_vol, s = p % cv->q_vol;
    size_t qw = s % (size_t)cv->q[2], qh = (s / (size_t)cv->q[2]) % (size_t)cv->q[1], qd = s / ((size_t)cv->q[2] * cv->q[1]);
    size_t od = qd * cv->step + cl->r[0], oh = qh * cv->step + cl->r[1], ow = qw * cv->step + cl->r[2];
    return n * (size_t)cv->cout * cv->out_vol + (od * cv->out[1] + oh) * cv->out[2] + ow;
}

/* im2col path: a block writes straight into y (and reads dy in place) when its columns are
   one sample's consecutive voxels. */
static int sf__conv_block_in_place(const sf__conv *cv)
{
    return !cv->up && cv->p0 / cv->q_vol == (cv->p0 + (size_t)cv->np - 1) / cv->q_vol;
}

#if SF__AVX512
/* --- direct convolution (AVX-512) ------------------------------------------------------------
   The im2col matrix is never formed: the input is copied once into a zero-padded grid, where
   every tap of every voxel is a fixed offset (shift[row]) from the voxel's own padded position.
   Forward and dx: the GEMM micro-kernel reads its 14 "A rows" (14 voxels) straight from the
   padded input, op(B) is W^T in 32-wide panels of output channels. dW: the 14 A rows are 14
   rows (channel, tap) of W and k runs over voxels, op(B) is dy^T. With at most 4 output
   channels the 32-wide panels would be mostly padding, so two kernels vectorize over voxels
   along the grid's lines instead. Every task owns a fixed set of outputs and sums them in a
   fixed order: the same bits for any thread count. */
typedef struct sf__dconv {
    const float *xp;             /* (N, C, P) padded input, P = pd[0] * pd[1] * pd[2] */
    int pd[3], lo[3];            /* padded dims and the padding before the first voxel */
    size_t pvol;
    int cin, n, q[3];            /* channels of xp; the grid the voxels run over */
    size_t q_vol;
    int rows, n_panels;
    int *shift;                  /* (rows) offset of each (channel, tap) row in xp */
    int *woff;                   /* (rows) its offset in a (Cin, k, k, k) block of W */
    float *bpack;                /* forward/dx: (n_panels, rows, 32); dW: (n_panels, kc, 32) */
    float *y;                    /* (N, cout, out): voxel q goes to q * step + r */
    int cout, out[3], step, r[3];
    size_t out_vol;
    int accumulate;              /* add to y instead of storing */
    const float *bias;           /* forward: (cout) added to each output once, or NULL */
    const float *g;              /* small kernels: (N, cout, q) compact input (dy for dW) */
    float *dw;                   /* dW target (cout, cin * k^3) */
    size_t w_stride;             /* cin * k^3 */
    const int *vsh;              /* dW: voxel offsets in xp of the current block */
    size_t v0;                   /* dW: the block's first voxel */
    int kc, n_groups, n_tasks, vpl, pack_tasks;
    int pw, tr;                  /* panel width (32 or 64) and tile rows (14 or 6) of the kernel */
} sf__dconv;

static void sf__dconv_kernel(int kc, const float *const *rp, const int *sh, const float *b, float *tile)
{
    const float *r0 = rp[0], *r1 = rp[1], *r2 = rp[2], *r3 = rp[3], *r4 = rp[4], *r5 = rp[5], *r6 = rp[6],
                *r7 = rp[7], *r8 = rp[8], *r9 = rp[9], *r10 = rp[10], *r11 = rp[11], *r12 = rp[12], *r13 = rp[13];
    int k;
#define SF__AT_SHIFT(i) r##i[sh[k]]
    SF__K_TILE(SF__AT_SHIFT, (void)0, SF__K_STORE)
#undef SF__AT_SHIFT
}

/* The same product as 6 rows x 64 columns: for 64 or more output channels. Half the row
   pointers of the 14 x 32 tile (which has more than the 16 general registers hold, so four
   are reloaded from the stack at every k) and 6 broadcasts per 24 FMAs instead of 14 per 28. */
#define SF__K6_DECL(i) __m512 d##i##0 = _mm512_setzero_ps(), d##i##1 = d##i##0, d##i##2 = d##i##0, d##i##3 = d##i##0;
#define SF__K6_STEP(i) { __m512 ai = _mm512_set1_ps(r##i[s]); d##i##0 = _mm512_fmadd_ps(ai, b0, d##i##0); \
                         d##i##1 = _mm512_fmadd_ps(ai, b1, d##i##1); d##i##2 = _mm512_fmadd_ps(ai, b2, d##i##2); \
                         d##i##3 = _mm512_fmadd_ps(ai, b3, d##i##3); }
#define SF__K6_STORE(i) { _mm512_storeu_ps(tile + (i) * 64, d##i##0); _mm512_storeu_ps(tile + (i) * 64 + 16, d##i##1); \
                          _mm512_storeu_ps(tile + (i) * 64 + 32, d##i##2); _mm512_storeu_ps(tile + (i) * 64 + 48, d##i##3); }
static void sf__dconv_kernel64(int kc, const float *const *rp, const int *sh, const float *b, float *tile)
{
    const float *r0 = rp[0], *r1 = rp[1], *r2 = rp[2], *r3 = rp[3], *r4 = rp[4], *r5 = rp[5];
    int k;
    SF__K6_DECL(0) SF__K6_DECL(1) SF__K6_DECL(2) SF__K6_DECL(3) SF__K6_DECL(4) SF__K6_DECL(5)
    for (k = 0; k < kc; k++) {
        __m512 b0 = _mm512_loadu_ps(b), b1 = _mm512_loadu_ps(b + 16), b2 = _mm512_loadu_ps(b + 32), b3 = _mm512_loadu_ps(b + 48);
        int s = sh[k];
        SF__K6_STEP(0) SF__K6_STEP(1) SF__K6_STEP(2) SF__K6_STEP(3) SF__K6_STEP(4) SF__K6_STEP(5)
        b += 64;
    }
    SF__K6_STORE(0) SF__K6_STORE(1) SF__K6_STORE(2) SF__K6_STORE(3) SF__K6_STORE(4) SF__K6_STORE(5)
}
#undef SF__K6_DECL
#undef SF__K6_STEP
#undef SF__K6_STORE

/* One tile of either shape. */
static void sf__dconv_tile(const sf__dconv *dc, int kc, const float *const *rp, const int *sh, const float *b, float *tile)
{
    if (dc->pw == 64) sf__dconv_kernel64(kc, rp, sh, b, tile);
    else sf__dconv_kernel(kc, rp, sh, b, tile);
}

/* Voxel v of the (N, q) grid: its offset in xp and in y (channel 0). */
static void sf__dconv_voxel(const sf__dconv *dc, size_t v, size_t *xo, size_t *yo)
{
    size_t n = v / dc->q_vol, s = v % dc->q_vol;
    size_t qw = s % (size_t)dc->q[2], qh = (s / (size_t)dc->q[2]) % (size_t)dc->q[1], qd = s / ((size_t)dc->q[2] * dc->q[1]);
    *xo = n * (size_t)dc->cin * dc->pvol + ((qd + (size_t)dc->lo[0]) * (size_t)dc->pd[1] + qh + (size_t)dc->lo[1]) * (size_t)dc->pd[2] +
          qw + (size_t)dc->lo[2];
    *yo = n * (size_t)dc->cout * dc->out_vol +
          ((qd * dc->step + (size_t)dc->r[0]) * (size_t)dc->out[1] + qh * dc->step + (size_t)dc->r[1]) * (size_t)dc->out[2] +
          qw * dc->step + (size_t)dc->r[2];
}

/* forward / dx, tr voxels x pw output channels per tile (14 x 32 or 6 x 64) */
static void sf__dconv_task(void *arg, int task)
{
    const sf__dconv *dc = (const sf__dconv *)arg;
    int g0 = (int)((long long)dc->n_groups * task / dc->n_tasks), g1 = (int)((long long)dc->n_groups * (task + 1) / dc->n_tasks);
    size_t total = (size_t)dc->n * dc->q_vol;
    int g, kb, p, i, j, tr = dc->tr, pw = dc->pw;
    float tile[14 * 32];          /* holds either tile (448 or 384 values) */
    for (kb = 0; kb < dc->rows; kb += SF__KC) {
        int kc = dc->rows - kb < SF__KC ? dc->rows - kb : SF__KC, first = kb == 0, last = kb + kc == dc->rows;
        for (g = g0; g < g1; g++) {
            const float *rp[14];
            size_t yi[14], xo;
            int h = 0;
            for (i = 0; i < tr; i++) {
                size_t v = (size_t)g * tr + (size_t)i;
                if (v >= total) { rp[i] = rp[0]; continue; }   /* the last group repeats a voxel, discarded */
                sf__dconv_voxel(dc, v, &xo, &yi[i]);
                rp[i] = dc->xp + xo;
                h++;
            }
            for (p = 0; p < dc->n_panels; p++) {
                int c0 = p * pw, w = dc->cout - c0 < pw ? dc->cout - c0 : pw;
                sf__dconv_tile(dc, kc, rp, dc->shift + kb, dc->bpack + ((size_t)p * dc->rows + (size_t)kb) * (size_t)pw, tile);
                for (j = 0; j < w; j++) {
                    float *yc = dc->y + (size_t)(c0 + j) * dc->out_vol;
                    const float *tc = tile + j;
                    if (!first || dc->accumulate) for (i = 0; i < h; i++) yc[yi[i]] += tc[i * pw];
                    else for (i = 0; i < h; i++) yc[yi[i]] = tc[i * pw];
                    if (last && dc->bias) for (i = 0; i < h; i++) yc[yi[i]] += dc->bias[c0 + j];
                }
            }
        }
    }
}

/* The two line kernels' shared inner step: row j's 16 lanes (masked load from PTR) times four
   broadcast values into its four accumulators a<j>0..a<j>3, for the six rows; and the copy of
   the named accumulators back into acc[6][4]. */
#define SF__SMALL_FMA4(j, PTR, MASK, v0, v1, v2, v3)                                                   \
    { __m512 xv = _mm512_maskz_loadu_ps(MASK, PTR);                                                    \
      a##j##0 = _mm512_fmadd_ps(xv, v0, a##j##0); a##j##1 = _mm512_fmadd_ps(xv, v1, a##j##1);          \
      a##j##2 = _mm512_fmadd_ps(xv, v2, a##j##2); a##j##3 = _mm512_fmadd_ps(xv, v3, a##j##3); }
#define SF__SMALL_ROWS(STEP) STEP(0) STEP(1) STEP(2) STEP(3) STEP(4) STEP(5)
#define SF__SMALL_SAVE(acc)                                                                            \
    acc[0][0] = a00; acc[0][1] = a01; acc[0][2] = a02; acc[0][3] = a03; acc[1][0] = a10; acc[1][1] = a11; \
    acc[1][2] = a12; acc[1][3] = a13; acc[2][0] = a20; acc[2][1] = a21; acc[2][2] = a22; acc[2][3] = a23; \
    acc[3][0] = a30; acc[3][1] = a31; acc[3][2] = a32; acc[3][3] = a33; acc[4][0] = a40; acc[4][1] = a41; \
    acc[4][2] = a42; acc[4][3] = a43; acc[5][0] = a50; acc[5][1] = a51; acc[5][2] = a52; acc[5][3] = a53;

/* Two lines of 8 in one vector: lanes 0-7 from p, lanes 8-15 from p + second (the line kernels'
   form for grids whose lines are 8 long); mk, when not full, clears whole vectors. */
static __m512 sf__load_line_pair(const float *p, size_t second, __mmask16 mk)
{
    return _mm512_mask_loadu_ps(_mm512_maskz_loadu_ps((__mmask16)(mk & 0x00FF), p), (__mmask16)(mk & 0xFF00), p + second);
}

/* forward along the grid's lines: 6 vectors of 16 voxels x 4 output channels per step, the
   channels in groups of 4. For at most 4 output channels (a 64-wide tile would be mostly
   padding) and for few rows (one input channel: the tile kernel's scatter of its 6 x 64
   results would cost as much as its 125 steps). Writes the compact (N, cout, q) grid dc->y
   (the caller scatters when step is 2), the bias added after the last row. */
#define SF__SMALL_V 6
static void sf__dconv_small_task(void *arg, int task)
{
    const sf__dconv *dc = (const sf__dconv *)arg;
    /* tasks own whole steps of 6 vectors: a step with fewer costs as much. Lines of 8 in an
       even count pair up, h and h + 1 in one vector (as in the dW line kernel): in the compact
       result they are 16 adjacent values */
    int pair = dc->q[2] == 8 && (dc->q[1] & 1) == 0;
    size_t pd2 = (size_t)dc->pd[2] - 8;
    size_t n_vec = (size_t)dc->n * dc->q[0] * dc->q[1] * (size_t)dc->vpl / (pair ? 2 : 1), n_units = (n_vec + SF__SMALL_V - 1) / SF__SMALL_V;
    size_t g0 = n_units * (size_t)task / (size_t)dc->n_tasks * SF__SMALL_V, g1 = n_units * (size_t)(task + 1) / (size_t)dc->n_tasks * SF__SMALL_V, g;
    /* rows in blocks of whole channels whose padded planes stay in L2 (~512 KB), all voxels
       per block: without it every 6 vectors would stream the whole input */
    int taps = dc->rows / dc->cin, cb = (int)(((size_t)1 << 17) / dc->pvol), kb, cg, n_cg = (dc->cout + 3) / 4;
    if (g1 > n_vec) g1 = n_vec;
    if (cb < 1) cb = 1;
    if (taps < 1) taps = 1;
    for (kb = 0; kb == 0 || kb < dc->rows; kb += cb * taps)
    for (g = g0; g < g1; g += SF__SMALL_V) {
        int k1 = dc->rows - kb < cb * taps ? dc->rows : kb + cb * taps;
        const float *pv[SF__SMALL_V];
        float *yv[SF__SMALL_V];
        __mmask16 mk[SF__SMALL_V];
        int nv = g1 - g < SF__SMALL_V ? (int)(g1 - g) : SF__SMALL_V, j, c, k;
        for (j = 0; j < SF__SMALL_V; j++) {
            size_t vec = g + (size_t)(j < nv ? j : 0), line = pair ? 2 * vec : vec / (size_t)dc->vpl, n = line / ((size_t)dc->q[0] * dc->q[1]);
            size_t lq = line % ((size_t)dc->q[0] * dc->q[1]), qd = lq / (size_t)dc->q[1], qh = lq % (size_t)dc->q[1];
            int w0 = pair ? 0 : (int)(vec % (size_t)dc->vpl) * 16, len = pair ? 16 : dc->q[2] - w0 < 16 ? dc->q[2] - w0 : 16;
            pv[j] = dc->xp + n * (size_t)dc->cin * dc->pvol + ((qd + (size_t)dc->lo[0]) * (size_t)dc->pd[1] + qh + (size_t)dc->lo[1]) * (size_t)dc->pd[2] +
                    (size_t)(w0 + dc->lo[2]);
            yv[j] = dc->y + n * (size_t)dc->cout * dc->q_vol + lq * (size_t)dc->q[2] + (size_t)w0;
            mk[j] = sf__mask16(j < nv ? len : 0);
        }
        for (cg = 0; cg < n_cg; cg++) {
            const float *wt = dc->bpack + (size_t)cg * dc->rows * 4;   /* (rows, 4) of this group */
            int nc = dc->cout - 4 * cg < 4 ? dc->cout - 4 * cg : 4;
            __m512 acc[SF__SMALL_V][4];
            for (j = 0; j < SF__SMALL_V; j++)
                for (c = 0; c < 4; c++)
                    acc[j][c] = kb && c < nc ? _mm512_maskz_loadu_ps(mk[j], yv[j] + (size_t)(4 * cg + c) * dc->q_vol) : _mm512_setzero_ps();
            {
                /* named registers: an indexed accumulator array would live in memory */
                __m512 a00 = acc[0][0], a01 = acc[0][1], a02 = acc[0][2], a03 = acc[0][3], a10 = acc[1][0], a11 = acc[1][1];
                __m512 a12 = acc[1][2], a13 = acc[1][3], a20 = acc[2][0], a21 = acc[2][1], a22 = acc[2][2], a23 = acc[2][3];
                __m512 a30 = acc[3][0], a31 = acc[3][1], a32 = acc[3][2], a33 = acc[3][3], a40 = acc[4][0], a41 = acc[4][1];
                __m512 a42 = acc[4][2], a43 = acc[4][3], a50 = acc[5][0], a51 = acc[5][1], a52 = acc[5][2], a53 = acc[5][3];
                const float *p0 = pv[0], *p1 = pv[1], *p2 = pv[2], *p3 = pv[3], *p4 = pv[4], *p5 = pv[5];
                __mmask16 m0 = mk[0], m1 = mk[1], m2 = mk[2], m3 = mk[3], m4 = mk[4], m5 = mk[5];
                if (pair) {
                    for (k = kb; k < k1; k++) {
                        const float *wk = wt + (size_t)k * 4;
                        __m512 w0 = _mm512_set1_ps(wk[0]), w1 = _mm512_set1_ps(wk[1]), w2 = _mm512_set1_ps(wk[2]), w3 = _mm512_set1_ps(wk[3]);
                        int sh = dc->shift[k];
#define SF__STEP(j) { __m512 xv = sf__load_line_pair(p##j + sh, pd2, m##j);                                              \
                      a##j##0 = _mm512_fmadd_ps(xv, w0, a##j##0); a##j##1 = _mm512_fmadd_ps(xv, w1, a##j##1);                               \
                      a##j##2 = _mm512_fmadd_ps(xv, w2, a##j##2); a##j##3 = _mm512_fmadd_ps(xv, w3, a##j##3); }
                        SF__SMALL_ROWS(SF__STEP)
#undef SF__STEP
                    }
                } else
                for (k = kb; k < k1; k++) {
                    const float *wk = wt + (size_t)k * 4;
                    __m512 w0 = _mm512_set1_ps(wk[0]), w1 = _mm512_set1_ps(wk[1]), w2 = _mm512_set1_ps(wk[2]), w3 = _mm512_set1_ps(wk[3]);
                    int sh = dc->shift[k];
#define SF__STEP(j) SF__SMALL_FMA4(j, p##j + sh, m##j, w0, w1, w2, w3)
                    SF__SMALL_ROWS(SF__STEP)
#undef SF__STEP
                }
                SF__SMALL_SAVE(acc)
            }
            for (j = 0; j < nv; j++)
                for (c = 0; c < nc; c++) {
                    __m512 v = acc[j][c];
                    if (dc->bias && k1 == dc->rows) v = _mm512_add_ps(v, _mm512_set1_ps(dc->bias[4 * cg + c]));
                    _mm512_mask_storeu_ps(yv[j] + (size_t)(4 * cg + c) * dc->q_vol, mk[j], v);
                }
        }
    }
}

/* In-register transpose of a 16 x 16 block: r[i] holds row i on entry and column i on exit. */
static void sf__transpose16(__m512 *r)
{
    __m512 t[16], u[16];
    int i, j;
    for (i = 0; i < 16; i += 2) { t[i] = _mm512_unpacklo_ps(r[i], r[i + 1]); t[i + 1] = _mm512_unpackhi_ps(r[i], r[i + 1]); }
    for (i = 0; i < 16; i += 4) {
        /* lane L of u[i + j]: column 4L + j of rows i..i+3 */
        u[i] = _mm512_castpd_ps(_mm512_unpacklo_pd(_mm512_castps_pd(t[i]), _mm512_castps_pd(t[i + 2])));
        u[i + 1] = _mm512_castpd_ps(_mm512_unpackhi_pd(_mm512_castps_pd(t[i]), _mm512_castps_pd(t[i + 2])));
        u[i + 2] = _mm512_castpd_ps(_mm512_unpacklo_pd(_mm512_castps_pd(t[i + 1]), _mm512_castps_pd(t[i + 3])));
        u[i + 3] = _mm512_castpd_ps(_mm512_unpackhi_pd(_mm512_castps_pd(t[i + 1]), _mm512_castps_pd(t[i + 3])));
    }
    for (j = 0; j < 4; j++) {
        __m512 alo = _mm512_shuffle_f32x4(u[j], u[4 + j], _MM_SHUFFLE(2, 0, 2, 0)), ahi = _mm512_shuffle_f32x4(u[j], u[4 + j], _MM_SHUFFLE(3, 1, 3, 1));
        __m512 blo = _mm512_shuffle_f32x4(u[8 + j], u[12 + j], _MM_SHUFFLE(2, 0, 2, 0)), bhi = _mm512_shuffle_f32x4(u[8 + j], u[12 + j], _MM_SHUFFLE(3, 1, 3, 1));
        r[j] = _mm512_shuffle_f32x4(alo, blo, _MM_SHUFFLE(2, 0, 2, 0));
        r[8 + j] = _mm512_shuffle_f32x4(alo, blo, _MM_SHUFFLE(3, 1, 3, 1));
        r[4 + j] = _mm512_shuffle_f32x4(ahi, bhi, _MM_SHUFFLE(2, 0, 2, 0));
        r[12 + j] = _mm512_shuffle_f32x4(ahi, bhi, _MM_SHUFFLE(3, 1, 3, 1));
    }
}

/* dW's operands for the voxel block [v0, v0 + kc): each voxel's offset in xp and its dy^T
   row (32-wide panels); tasks own voxel ranges. 16 voxels at a time: each channel's 16 values
   are one load (a gather when they are not adjacent, as in a parity class), turned into 16
   voxel rows by a transpose. Reading the 64 channels of one voxel at a time instead, 16 KB
   apart in a 16^3 grid, all fell into one L1 set: every read missed, and the packing took
   three times the multiply-adds of the first layer's dW. */
static void sf__dconv_dw_pack_task(void *arg, int task)
{
    const sf__dconv *dc = (const sf__dconv *)arg;
    int n_tasks = dc->pack_tasks, width = dc->n_panels * dc->pw;
    size_t a = (size_t)dc->kc * (size_t)task / (size_t)n_tasks, b = (size_t)dc->kc * (size_t)(task + 1) / (size_t)n_tasks, v, xo, yo;
    for (v = a; v < b; v += 16) {
        int cnt = b - v < 16 ? (int)(b - v) : 16, i, c0, adjacent = 1;
        int rel[16];
        size_t base = 0;
        __mmask16 mk = sf__mask16(cnt);
        __m512i relv;
        for (i = 0; i < cnt; i++) {
            sf__dconv_voxel(dc, dc->v0 + v + (size_t)i, &xo, &yo);
            ((int *)dc->vsh)[v + (size_t)i] = (int)xo;
            if (i == 0) base = yo;
            rel[i] = (int)(yo - base);   /* within two samples' dy: fits, as the xp offsets do */
            adjacent &= rel[i] == i;
        }
        for (; i < 16; i++) rel[i] = 0;
        relv = _mm512_loadu_si512((const void *)rel);
        for (c0 = 0; c0 < width; c0 += 16) {
            __m512 r[16];
            float *dst = dc->bpack + ((size_t)(c0 / dc->pw) * dc->kc + v) * (size_t)dc->pw + (size_t)(c0 % dc->pw);
            for (i = 0; i < 16; i++) {
                const float *src = dc->g + base + (size_t)(c0 + i) * dc->out_vol;
                if (c0 + i >= dc->cout) r[i] = _mm512_setzero_ps();
                else if (adjacent) r[i] = _mm512_maskz_loadu_ps(mk, src);
                else r[i] = _mm512_mask_i32gather_ps(_mm512_setzero_ps(), mk, relv, src, 4);
            }
            sf__transpose16(r);
            for (i = 0; i < cnt; i++) _mm512_storeu_ps(dst + (size_t)i * dc->pw, r[i]);
        }
    }
}

/* dW, tr rows of W x pw output channels per tile, k over the voxels of one block */
static void sf__dconv_dw_task(void *arg, int task)
{
    const sf__dconv *dc = (const sf__dconv *)arg;
    int tr = dc->tr, pw = dc->pw;
    int n_rg = (dc->rows + tr - 1) / tr, g0 = (int)((long long)n_rg * task / dc->n_tasks), g1 = (int)((long long)n_rg * (task + 1) / dc->n_tasks);
    int g, p, i, j;
    float tile[14 * 32];
    for (g = g0; g < g1; g++) {
        const float *rp[14];
        int h = dc->rows - g * tr < tr ? dc->rows - g * tr : tr;
        for (i = 0; i < tr; i++) rp[i] = dc->xp + dc->shift[g * tr + (i < h ? i : 0)];
        for (p = 0; p < dc->n_panels; p++) {
            int c0 = p * pw, w = dc->cout - c0 < pw ? dc->cout - c0 : pw;
            sf__dconv_tile(dc, dc->kc, rp, dc->vsh, dc->bpack + (size_t)p * dc->kc * (size_t)pw, tile);
            for (i = 0; i < h; i++) {
                float *d = dc->dw + (size_t)dc->woff[g * tr + i] + (size_t)c0 * dc->w_stride;
                for (j = 0; j < w; j++) d[(size_t)j * dc->w_stride] += tile[i * pw + j];
            }
        }
    }
}

/* dW with at most 4 output channels: 6 rows x 4 channels of 16-lane partial sums over the
   voxels, reduced at the end; g is the compact (N, cout, q) dy. Tasks own groups of 6 rows. */
static void sf__dconv_dw_small_task(void *arg, int task)
{
    const sf__dconv *dc = (const sf__dconv *)arg;
    int n_rg = (dc->rows + SF__SMALL_V - 1) / SF__SMALL_V, nc = dc->cout;
    int g0 = (int)((long long)n_rg * task / dc->n_tasks), g1 = (int)((long long)n_rg * (task + 1) / dc->n_tasks), g, j, c;
    size_t n_lines = (size_t)dc->n * dc->q[0] * dc->q[1], line, n, qd, qh;
    int paired = dc->q[2] == 8 && (dc->q[1] & 1) == 0;
    for (g = g0; g < g1; g++) {
        __m512 acc[SF__SMALL_V][4];
        int nr = dc->rows - g * SF__SMALL_V < SF__SMALL_V ? dc->rows - g * SF__SMALL_V : SF__SMALL_V;
        const float *rp[SF__SMALL_V];
        __m512 a00, a01, a02, a03, a10, a11, a12, a13, a20, a21, a22, a23, a30, a31, a32, a33, a40, a41, a42, a43, a50, a51, a52, a53;
        const float *r0, *r1, *r2, *r3, *r4, *r5;
        for (j = 0; j < SF__SMALL_V; j++) rp[j] = dc->xp + dc->shift[g * SF__SMALL_V + (j < nr ? j : 0)];
        r0 = rp[0]; r1 = rp[1]; r2 = rp[2]; r3 = rp[3]; r4 = rp[4]; r5 = rp[5];
        a00 = a01 = a02 = a03 = a10 = a11 = a12 = a13 = a20 = a21 = a22 = a23 = _mm512_setzero_ps();
        a30 = a31 = a32 = a33 = a40 = a41 = a42 = a43 = a50 = a51 = a52 = a53 = _mm512_setzero_ps();
        if (paired) {
            /* lines of 8 (an upconvolution's classes at 16^3 outputs, a conv at 8^3): lines h
               and h + 1 share each vector, lanes 8-15 taking the second (half the multiply-adds);
               in the compact dy they are 16 adjacent values */
            size_t pd2 = (size_t)dc->pd[2] - 8;
            for (line = 0, n = 0, qd = 0, qh = 0; line < n_lines; line += 2) {
                size_t lq = qd * (size_t)dc->q[1] + qh;
                size_t xo = n * (size_t)dc->cin * dc->pvol + ((qd + (size_t)dc->lo[0]) * (size_t)dc->pd[1] + qh + (size_t)dc->lo[1]) * (size_t)dc->pd[2] +
                            (size_t)dc->lo[2];
                const float *gl = dc->g + n * (size_t)dc->cout * dc->q_vol + lq * 8;
                __m512 d0 = _mm512_loadu_ps(gl), d1 = nc > 1 ? _mm512_loadu_ps(gl + dc->q_vol) : _mm512_setzero_ps();
                __m512 d2 = nc > 2 ? _mm512_loadu_ps(gl + 2 * dc->q_vol) : _mm512_setzero_ps();
                __m512 d3 = nc > 3 ? _mm512_loadu_ps(gl + 3 * dc->q_vol) : _mm512_setzero_ps();
                qh += 2;
                if (qh == (size_t)dc->q[1]) { qh = 0; if (++qd == (size_t)dc->q[0]) { qd = 0; n++; } }
#define SF__STEP(j) { __m512 xv = sf__load_line_pair(r##j + xo, pd2, (__mmask16)0xFFFF);                        \
                      a##j##0 = _mm512_fmadd_ps(xv, d0, a##j##0); a##j##1 = _mm512_fmadd_ps(xv, d1, a##j##1);             \
                      a##j##2 = _mm512_fmadd_ps(xv, d2, a##j##2); a##j##3 = _mm512_fmadd_ps(xv, d3, a##j##3); }
                SF__SMALL_ROWS(SF__STEP)
#undef SF__STEP
            }
        }
        for (line = paired ? n_lines : 0, n = 0, qd = 0, qh = 0; line < n_lines; line++) {
            /* (n, qd, qh) of the line by counting: a division per line cost more than its vector */
            size_t lq = qd * (size_t)dc->q[1] + qh;
            size_t xo = n * (size_t)dc->cin * dc->pvol + ((qd + (size_t)dc->lo[0]) * (size_t)dc->pd[1] + qh + (size_t)dc->lo[1]) * (size_t)dc->pd[2] +
                        (size_t)dc->lo[2];
            const float *gl = dc->g + n * (size_t)dc->cout * dc->q_vol + lq * (size_t)dc->q[2];
            int w0;
            if (++qh == (size_t)dc->q[1]) { qh = 0; if (++qd == (size_t)dc->q[0]) { qd = 0; n++; } }
            for (w0 = 0; w0 < dc->q[2]; w0 += 16) {
                int len = dc->q[2] - w0 < 16 ? dc->q[2] - w0 : 16;
                __mmask16 mk = sf__mask16(len);
                __m512 d0 = _mm512_maskz_loadu_ps(mk, gl + w0);
                __m512 d1 = nc > 1 ? _mm512_maskz_loadu_ps(mk, gl + dc->q_vol + w0) : _mm512_setzero_ps();
                __m512 d2 = nc > 2 ? _mm512_maskz_loadu_ps(mk, gl + 2 * dc->q_vol + w0) : _mm512_setzero_ps();
                __m512 d3 = nc > 3 ? _mm512_maskz_loadu_ps(mk, gl + 3 * dc->q_vol + w0) : _mm512_setzero_ps();
#define SF__STEP(j) SF__SMALL_FMA4(j, r##j + xo + (size_t)w0, mk, d0, d1, d2, d3)
                SF__SMALL_ROWS(SF__STEP)
#undef SF__STEP
            }
        }
        SF__SMALL_SAVE(acc)
        for (j = 0; j < nr; j++)
            for (c = 0; c < nc; c++)
                dc->dw[(size_t)c * dc->w_stride + (size_t)dc->woff[g * SF__SMALL_V + j]] += _mm512_cvtss_f32(sf__v_allsum(acc[j][c]));
    }
}

/* Copies grid positions q * step + r of src (N, C, sdims) into a zero-padded (N, C, pd). */
typedef struct sf__dpad {
    const float *src;
    float *dst;
    int sd[3], step, r[3], q[3], pd[3], lo[3];
} sf__dpad;

static void sf__dpad_task(void *arg, int task)
{
    const sf__dpad *pp = (const sf__dpad *)arg;
    size_t pvol = (size_t)pp->pd[0] * pp->pd[1] * pp->pd[2], svol = (size_t)pp->sd[0] * pp->sd[1] * pp->sd[2];
    const float *s = pp->src + (size_t)task * svol;
    float *d = pp->dst + (size_t)task * pvol;
    int a, b, c;
    if (pvol != (size_t)pp->q[0] * pp->q[1] * pp->q[2]) memset(d, 0, sizeof(float) * pvol);
    for (a = 0; a < pp->q[0]; a++)
        for (b = 0; b < pp->q[1]; b++) {
            const float *sl = s + ((size_t)(a * pp->step + pp->r[0]) * pp->sd[1] + (size_t)(b * pp->step + pp->r[1])) * pp->sd[2] + pp->r[2];
            float *dl = d + ((size_t)(a + pp->lo[0]) * pp->pd[1] + (size_t)(b + pp->lo[1])) * pp->pd[2] + pp->lo[2];
            if (pp->step == 1) memcpy(dl, sl, sizeof(float) * (size_t)pp->q[2]);
            else for (c = 0; c < pp->q[2]; c++) dl[c] = sl[(size_t)c * pp->step];
        }
}

/* Padded copy of n * c planes: src positions q * step + r, with lo/hi padding (0 for none). */
static float *sf__dconv_pad(sf_tape *t, const float *src, int planes, const int sdims[3], int step, const int r[3],
                            const int q[3], const int lo[3], const int pd[3])
{
    sf__dpad pp;
    int a;
    memset(&pp, 0, sizeof pp);
    for (a = 0; a < 3; a++) { pp.sd[a] = sdims[a]; pp.r[a] = r[a]; pp.q[a] = q[a]; pp.pd[a] = pd[a]; pp.lo[a] = lo[a]; }
    pp.src = src;
    pp.step = step;
    pp.dst = (float *)sf__talloc(t, (size_t)planes * pd[0] * pd[1] * pd[2], sizeof(float));
    if (pp.dst) sf_parallel_run(t->ctx, planes, sf__dpad_task, &pp);
    return pp.dst;
}

/* Sets up a class for the direct kernels: the padded copy of src (its channels read at
   positions q * sstep + sr), the row shifts (taps negated for dx) and W offsets. */
static int sf__dconv_prepare(sf_tape *t, const sf__conv *cv, const sf__conv_class *cl, int transposed,
                             const float *src, const int sdims[3], int sstep, const int sr[3], sf__dconv *dc,
                             float **xp_cache)
{
    int a, j, row, ci, jd, jh, jw, sg = transposed ? -1 : 1, c;
    size_t kk = (size_t)cv->k * cv->k * cv->k;
    memset(dc, 0, sizeof *dc);
    for (a = 0; a < 3; a++) {
        /* the input x gets one padding that serves every class (so forward and dW share one
           copy, *xp_cache); dy (dx pass) is a different subgrid per class anyway */
        int mn = 0, mx = 0;
        for (c = 0; c < (transposed ? 1 : cv->n_cls); c++) {
            const sf__conv_class *k = transposed ? cl : &cv->cls[c];
            for (j = 0; j < k->ntap[a]; j++) {
                int o = sg * k->off[a][j];
                if (o < mn) mn = o;
                if (o > mx) mx = o;
            }
        }
        dc->lo[a] = -mn;
        dc->q[a] = cv->q[a];
        dc->pd[a] = cv->q[a] + mx - mn;
    }
    dc->pvol = (size_t)dc->pd[0] * dc->pd[1] * dc->pd[2];
    dc->q_vol = cv->q_vol;
    dc->cin = transposed ? cv->cout : cv->cin;
    dc->n = cv->n;
    dc->rows = dc->cin * cl->taps;
    dc->vpl = (cv->q[2] + 15) / 16;
    if (xp_cache && *xp_cache) dc->xp = *xp_cache;
    else {
        dc->xp = sf__dconv_pad(t, src, cv->n * dc->cin, sdims, sstep, sr, dc->q, dc->lo, dc->pd);
        if (xp_cache) *xp_cache = (float *)dc->xp;
    }
    dc->shift = (int *)sf__talloc(t, (size_t)(dc->rows ? dc->rows : 1), sizeof(int));
    dc->woff = (int *)sf__talloc(t, (size_t)(dc->rows ? dc->rows : 1), sizeof(int));
    if (!dc->xp || !dc->shift || !dc->woff) return 0;
    row = 0;
    for (ci = 0; ci < dc->cin; ci++)
        for (jd = 0; jd < cl->ntap[0]; jd++)
            for (jh = 0; jh < cl->ntap[1]; jh++)
                for (jw = 0; jw < cl->ntap[2]; jw++, row++) {
                    dc->shift[row] = (int)((size_t)ci * dc->pvol) +
                                     (sg * cl->off[0][jd] * dc->pd[1] + sg * cl->off[1][jh]) * dc->pd[2] + sg * cl->off[2][jw];
                    dc->woff[row] = (int)((size_t)ci * kk + ((size_t)cl->tap[0][jd] * cv->k + cl->tap[1][jh]) * cv->k + cl->tap[2][jw]);
                }
    return 1;
}

/* The padded input's offsets must fit an int. */
static int sf__dconv_fits(const sf__conv *cv)
{
    double pv = (double)(cv->q[0] + cv->k) * (cv->q[1] + cv->k) * (cv->q[2] + cv->k);
    return pv * (double)cv->n * (double)(cv->cin > cv->cout ? cv->cin : cv->cout) < 2e9;
}

/* W^T in 32-wide panels of output channels, b(row = (ci, tap), co); tasks own row ranges */
typedef struct sf__dconv_wpack {
    sf__dconv *dc;
    const sf__conv *cv;
    const sf__conv_class *cl;
    const float *w;
    int transposed, n_tasks;
} sf__dconv_wpack;

/* The tile for dc->cout output channels: 6 x 64 when they come in 64s, else 14 x 32. */
static void sf__dconv_shape(sf__dconv *dc)
{
    dc->pw = dc->cout % 64 == 0 ? 64 : 32;
    dc->tr = dc->pw == 64 ? 6 : 14;
    dc->n_panels = (dc->cout + dc->pw - 1) / dc->pw;
}

static void sf__dconv_wpack_task(void *arg, int task)
{
    const sf__dconv_wpack *wp = (const sf__dconv_wpack *)arg;
    const sf__dconv *dc = wp->dc;
    size_t kk = (size_t)wp->cv->k * wp->cv->k * wp->cv->k, rows = (size_t)dc->rows, cstride = (size_t)wp->cv->cin * kk;
    int taps = wp->cl->taps, pw = dc->pw, col;
    /* The rows are (a, t): a channel a and its t-th live tap, at W offset woff[t] within a
       filter (woff[row] = a kk + woff[t]). Forward: b(row, co) = W[co, a, tap]; dx: the rows
       run over W's output channels and the columns over its inputs, b(row, ci) = W[a, ci, tap]. */
    if (wp->transposed) {
        /* a channel's taps of one column at a time: W is read in the order of memory and the
           writes stay in the channel's rows of the panels (16000 x 64: 1.5 -> 0.7 ms) */
        int n_a = taps ? dc->rows / taps : 0, a, tp;
        int a0 = (int)((long long)n_a * task / wp->n_tasks), a1 = (int)((long long)n_a * (task + 1) / wp->n_tasks);
        for (a = a0; a < a1; a++)
            for (col = 0; col < dc->n_panels * pw; col++) {
                float *b = dc->bpack + ((size_t)(col / pw) * rows + (size_t)a * (size_t)taps) * (size_t)pw + (size_t)(col % pw);
                const float *wa = wp->w + (size_t)a * cstride + (size_t)col * kk;
                if (col >= dc->cout) { for (tp = 0; tp < taps; tp++) b[(size_t)tp * pw] = 0.0f; continue; }
                for (tp = 0; tp < taps; tp++) b[(size_t)tp * pw] = wa[dc->woff[tp]];
            }
        return;
    }
    {
        /* forward: a blocked transpose, 64 rows at a time; the reads of W run along its taps
           and the writes stay in a 16 KB block of the panel (in the order above, the writes
           of one channel span all output channels' panels, and it measured slower) */
        int r0 = (int)((long long)dc->rows * task / wp->n_tasks), r1 = (int)((long long)dc->rows * (task + 1) / wp->n_tasks), rb, row;
        for (rb = r0; rb < r1; rb += 64) {
            int re = rb + 64 < r1 ? rb + 64 : r1;
            for (col = 0; col < dc->n_panels * pw; col++) {
                float *b = dc->bpack + ((size_t)(col / pw) * rows + (size_t)rb) * (size_t)pw + (size_t)(col % pw);
                const float *wc = wp->w + (size_t)col * cstride;
                if (col >= dc->cout) { for (row = rb; row < re; row++, b += pw) *b = 0.0f; continue; }
                for (row = rb; row < re; row++, b += pw) *b = wc[dc->woff[row]];
            }
        }
    }
}

/* Forward (transposed = 0: x -> y, plus the bias when not NULL) or dx (transposed = 1:
   dy -> dx, accumulated) of a class. */
static int sf__dconv_run(sf_tape *t, const sf__conv *cv, const sf__conv_class *cl, int transposed,
                         const float *src, const float *w, const float *bias, float *dst, float **xp_cache)
{
    const int zero3[3] = {0, 0, 0};
    sf__dconv dc;
    int a, j, row;
    size_t kk = (size_t)cv->k * cv->k * cv->k;
    if (transposed) { if (!sf__dconv_prepare(t, cv, cl, 1, src, cv->out, cv->step, cl->r, &dc, NULL)) return 0; }
    else if (!sf__dconv_prepare(t, cv, cl, 0, src, cv->in, 1, zero3, &dc, xp_cache)) return 0;
    dc.cout = transposed ? cv->cin : cv->cout;
    dc.step = transposed ? 1 : cv->step;
    for (a = 0; a < 3; a++) { dc.out[a] = transposed ? cv->in[a] : cv->out[a]; dc.r[a] = transposed ? 0 : cl->r[a]; }
    dc.out_vol = (size_t)dc.out[0] * dc.out[1] * dc.out[2];
    dc.y = dst;
    dc.accumulate = transposed;
    dc.bias = transposed ? NULL : bias;
    if (!transposed && (dc.cout <= 4 || dc.rows == 0 || (dc.rows <= 128 && cv->q[2] % 16 == 0))) {
        /* along lines: W^T as (groups of 4 channels, rows, 4); a compact result scattered to
           its class positions */
        int cg, n_cg = (dc.cout + 3) / 4;
        float *yc = cv->step == 1 ? dst : (float *)sf__talloc(t, (size_t)cv->n * dc.cout * cv->q_vol, sizeof(float));
        dc.bpack = (float *)sf__talloc(t, (size_t)n_cg * (dc.rows ? dc.rows : 1) * 4, sizeof(float));
        if (!yc || !dc.bpack) return 0;
        for (cg = 0; cg < n_cg; cg++)
            for (row = 0; row < dc.rows; row++)
                for (j = 0; j < 4; j++)
                    dc.bpack[((size_t)cg * dc.rows + (size_t)row) * 4 + j] =
                        4 * cg + j < dc.cout ? w[(size_t)(4 * cg + j) * cv->cin * kk + (size_t)dc.woff[row]] : 0.0f;
        dc.y = yc;
        {
            size_t units = ((size_t)cv->n * cv->q[0] * cv->q[1] * (size_t)dc.vpl + SF__SMALL_V - 1) / SF__SMALL_V;
            dc.n_tasks = t->ctx->parallel_for ? (units < 32 ? (int)units : 32) : 1;
        }
        sf_parallel_run(t->ctx, dc.n_tasks, sf__dconv_small_task, &dc);
        if (cv->step != 1) {
            size_t v, yo, xo;
            int c;
            for (v = 0; v < (size_t)cv->n * cv->q_vol; v++) {
                sf__dconv_voxel(&dc, v, &xo, &yo);
                for (c = 0; c < dc.cout; c++)
                    dst[yo + (size_t)c * dc.out_vol] = yc[(v / cv->q_vol * (size_t)dc.cout + (size_t)c) * cv->q_vol + v % cv->q_vol];
            }
        }
        return 1;
    }
    sf__dconv_shape(&dc);
    dc.bpack = (float *)sf__talloc(t, (size_t)dc.n_panels * (dc.rows ? dc.rows : 1) * (size_t)dc.pw, sizeof(float));
    if (!dc.bpack) return 0;
    {
        sf__dconv_wpack wp;
        wp.dc = &dc; wp.cv = cv; wp.cl = cl; wp.w = w; wp.transposed = transposed;
        wp.n_tasks = t->ctx->parallel_for && dc.rows >= 256 ? 16 : 1;
        sf_parallel_run(t->ctx, wp.n_tasks, sf__dconv_wpack_task, &wp);
    }
    dc.n_groups = (int)(((size_t)cv->n * cv->q_vol + (size_t)dc.tr - 1) / (size_t)dc.tr);
    dc.n_tasks = t->ctx->parallel_for ? (dc.n_groups < 64 ? dc.n_groups : 64) : 1;
    sf_parallel_run(t->ctx, dc.n_tasks, sf__dconv_task, &dc);
    return 1;
}

/* dW += sum over voxels of dy (class positions) x the padded input at each row's tap. */
static int sf__dconv_dw(sf_tape *t, const sf__conv *cv, const sf__conv_class *cl, const float *x, const float *dy, float *dw,
                        float **xp_cache)
{
    const int zero3[3] = {0, 0, 0};
    sf__dconv dc;
    size_t total = (size_t)cv->n * cv->q_vol, v0;
    int a;
    if (!sf__dconv_prepare(t, cv, cl, 0, x, cv->in, 1, zero3, &dc, xp_cache)) return 0;
    dc.cout = cv->cout;
    dc.step = cv->step;
    for (a = 0; a < 3; a++) { dc.out[a] = cv->out[a]; dc.r[a] = cl->r[a]; }
    dc.out_vol = cv->out_vol;
    dc.dw = dw;
    dc.w_stride = (size_t)cv->cin * cv->k * cv->k * cv->k;
    if (dc.rows == 0) return 1;
    if (dc.cout <= 4) {
        /* (more output channels in groups of 4, as the forward's line kernel takes them,
           measured slower than the tiles at batch 8: every row group streams dy again) */
        /* dy of the class as a compact (N, cout, q) grid */
        int groups = (dc.rows + SF__SMALL_V - 1) / SF__SMALL_V;
        dc.g = cv->step == 1 ? dy : sf__dconv_pad(t, dy, cv->n * dc.cout, cv->out, cv->step, cl->r, cv->q, zero3, cv->q);
        if (!dc.g) return 0;
        dc.n_tasks = t->ctx->parallel_for ? (groups < 32 ? groups : 32) : 1;
        sf_parallel_run(t->ctx, dc.n_tasks, sf__dconv_dw_small_task, &dc);
        return 1;
    }
    sf__dconv_shape(&dc);
    dc.bpack = (float *)sf__talloc(t, (size_t)dc.n_panels * SF__KC * (size_t)dc.pw, sizeof(float));
    dc.vsh = (int *)sf__talloc(t, SF__KC, sizeof(int));
    if (!dc.bpack || !dc.vsh) return 0;
    dc.n_tasks = t->ctx->parallel_for ? ((dc.rows + dc.tr - 1) / dc.tr < 32 ? (dc.rows + dc.tr - 1) / dc.tr : 32) : 1;
    dc.g = dy;
    for (v0 = 0; v0 < total; v0 += SF__KC) {
        dc.kc = total - v0 < SF__KC ? (int)(total - v0) : SF__KC;
        dc.v0 = v0;
        dc.pack_tasks = t->ctx->parallel_for ? 8 : 1;
        sf_parallel_run(t->ctx, dc.pack_tasks, sf__dconv_dw_pack_task, &dc);
        sf_parallel_run(t->ctx, dc.n_tasks, sf__dconv_dw_task, &dc);
    }
    return 1;
}
#endif

/* The direct AVX-512 kernels take every class of a layer whose padded offsets fit an int. */
static int sf__conv_uses_direct(const sf__conv *cv)
{
#if SF__AVX512
    return sf__dconv_fits(cv);
#else
    (void)cv;
    return 0;
#endif
}

static int sf__conv_check(sf_tape *t, const char *who, sf_tensor *x, sf_tensor *w, sf_tensor *b)
{
    char sx[64], sw[64];
    if (x->ndim != 5 || w->ndim != 5 || w->shape[1] != x->shape[1] || w->shape[2] != w->shape[3] ||
        w->shape[2] != w->shape[4] || (w->shape[2] & 1) == 0 || w->shape[2] > SF_CONV3D_MAX_KERNEL ||
        (b && b->size != (size_t)w->shape[0])) {
        sf__fail(t, SF_ERR_SHAPE, "%s: input %s (N, Cin, D, H, W) does not fit weight %s (Cout, Cin, k, k, k), k odd <= %d%s",
                 who, sf_tensor_shape_str(x, sx, sizeof sx), sf_tensor_shape_str(w, sw, sizeof sw),
                 SF_CONV3D_MAX_KERNEL, b && b->size != (size_t)w->shape[0] ? ", or the bias" : "");
        return 0;
    }
    return 1;
}

static void sf__conv_backward(sf_tape *t, sf__node *nd)
{
    sf_tensor *x = nd->in[0], *w = nd->in[1], *b = nd->in[2], *y = nd->out;
    float *gx = sf__grad(t, x), *gw = sf__grad(t, w), *gb = sf__grad(t, b);
    float *xp = (float *)nd->aux;   /* the forward's padded input (direct kernels), or NULL */
    sf__conv cv;
    (void)xp;
    float *col, *wc = NULL, *dwc = NULL, *dyc;
    size_t total, p0, maxrows = 0;
    int r, cols, i, co;
    sf_result res = SF_OK;
    if (t->error) return;
    sf__conv_setup(&cv, x, w, nd->i[0]);
    for (r = 0; r < cv.n_cls; r++) if ((size_t)cv.cls[r].rows > maxrows) maxrows = (size_t)cv.cls[r].rows;
    cols = sf__conv_block_cols(&cv, (int)maxrows);
    col = dyc = NULL;
    if (!sf__conv_uses_direct(&cv)) {
        col = (float *)sf__talloc(t, maxrows * (size_t)cols, sizeof(float));
        dyc = (float *)sf__talloc(t, (size_t)cv.cout * cols, sizeof(float));
        if (cv.up) {
            wc = (float *)sf__talloc(t, (size_t)cv.cout * maxrows, sizeof(float));
            dwc = (float *)sf__talloc(t, (size_t)cv.cout * maxrows, sizeof(float));
        }
        if (!col || !dyc || (cv.up && (!wc || !dwc))) return;
    }
    cv.x = x->data;
    cv.dx = gx;
    total = (size_t)cv.n * cv.q_vol;
    if (gb)
        for (i = 0; i < cv.n; i++)
            for (co = 0; co < cv.cout; co++) {
                gb[co] += sf__sum(y->grad + ((size_t)i * cv.cout + co) * cv.out_vol, cv.out_vol);
            }
    for (r = 0; r < cv.n_cls && res == SF_OK; r++) {
        const sf__conv_class *cl = &cv.cls[r];
        const float *wr = w->data;
        float *dwr = gw;
        int im2col_dx = gx != NULL;
        cv.cl = cl;
#if SF__AVX512
        if (sf__conv_uses_direct(&cv)) {
            if ((gx && !sf__dconv_run(t, &cv, cl, 1, y->grad, w->data, NULL, gx, NULL)) ||
                (gw && !sf__dconv_dw(t, &cv, cl, x->data, y->grad, gw, &xp)))
                return;
            continue;
        }
#endif
        if (cv.up) {
            sf__conv_class_weights(&cv, cl, w->data, wc, 0);
            wr = wc;
            if (gw) { memset(dwc, 0, sizeof(float) * (size_t)cv.cout * cl->rows); dwr = dwc; }
        }
        for (p0 = 0; p0 < total && res == SF_OK; p0 += (size_t)cols) {
            const float *dy;
            int ld;
            cv.p0 = p0;
            cv.np = total - p0 < (size_t)cols ? (int)(total - p0) : cols;
            if (sf__conv_block_in_place(&cv)) {
                dy = y->grad + (p0 / cv.q_vol) * cv.cout * cv.out_vol + p0 % cv.q_vol;
                ld = (int)cv.out_vol;
            } else {
                for (i = 0; i < cv.np; i++) {
                    size_t o = sf__conv_out_index(&cv, cl, p0 + (size_t)i);
                    for (co = 0; co < cv.cout; co++) dyc[(size_t)co * cv.np + i] = y->grad[o + (size_t)co * cv.out_vol];
                }
                dy = dyc;
                ld = cv.np;
            }
            if (gw) {                                        /* dW (Cout, rows) += dy col^T */
                cv.col = col;
                sf__conv_im2col(t->ctx, &cv, sf__im2col_task, cl->rows);
                res = sf_sgemm(t->ctx, 0, 1, cv.cout, cl->rows, cv.np, 1.0f, dy, ld, col, cv.np, 1.0f, dwr, cl->rows);
            }
            if (im2col_dx && res == SF_OK) {                 /* dcol (rows, np) = W^T dy, then col2im */
                res = sf_sgemm(t->ctx, 1, 0, cl->rows, cv.np, cv.cout, 1.0f, wr, cl->rows, dy, ld, 0.0f, col, cv.np);
                cv.col = col;
                if (res == SF_OK) sf__conv_im2col(t->ctx, &cv, sf__col2im_task, cv.cin);
            }
        }
        if (cv.up && gw) sf__conv_class_weights(&cv, cl, gw, dwc, 1);
    }
    if (res != SF_OK) sf__fail(t, res, "%s", t->ctx->message);
}

static sf_tensor *sf__conv_op(sf_tape *t, sf_tensor *x, sf_tensor *w, sf_tensor *b, int up)
{
    int shape[5], r, cols, i, co;
    sf__conv cv;
    sf_tensor *y;
    float *col, *wc = NULL, *yc, *xp = NULL;
    size_t total, p0, maxrows = 0;
    sf__node *nd;
    if (!x || !w) return NULL;
    if (!sf__conv_check(t, up ? "sf_upconv3d" : "sf_conv3d", x, w, b)) return NULL;
    sf__conv_setup(&cv, x, w, up);
    shape[0] = cv.n; shape[1] = cv.cout; shape[2] = cv.out[0]; shape[3] = cv.out[1]; shape[4] = cv.out[2];
    y = sf__new(t, 5, shape);
    if (!y) return NULL;
    for (r = 0; r < cv.n_cls; r++) if ((size_t)cv.cls[r].rows > maxrows) maxrows = (size_t)cv.cls[r].rows;
    cols = sf__conv_block_cols(&cv, (int)maxrows);
    col = yc = NULL;
    if (!sf__conv_uses_direct(&cv)) {      /* the im2col workspace, only where it is used */
        col = (float *)sf__talloc(t, maxrows * (size_t)cols, sizeof(float));
        yc = (float *)sf__talloc(t, (size_t)cv.cout * cols, sizeof(float));
        if (up) wc = (float *)sf__talloc(t, (size_t)cv.cout * maxrows, sizeof(float));
        if (!col || !yc || (up && !wc)) return NULL;
    }
    cv.x = x->data;
    cv.col = col;
    total = (size_t)cv.n * cv.q_vol;
    /* a class without taps (k = 1: the voxels off the corners) outputs only the bias */
    for (r = 0; r < cv.n_cls; r++) if (cv.cls[r].rows == 0) memset(y->data, 0, y->size * sizeof(float));
    for (r = 0; r < cv.n_cls; r++) {
        const sf__conv_class *cl = &cv.cls[r];
        const float *wr = w->data;
        cv.cl = cl;
#if SF__AVX512
        if (sf__conv_uses_direct(&cv)) {
            if (!sf__dconv_run(t, &cv, cl, 0, x->data, w->data, b ? b->data : NULL, y->data, &xp)) return NULL;
            continue;
        }
#endif
        if (up) { sf__conv_class_weights(&cv, cl, w->data, wc, 0); wr = wc; }
        for (p0 = 0; p0 < total; p0 += (size_t)cols) {
            int in_place;
            cv.p0 = p0;
            cv.np = total - p0 < (size_t)cols ? (int)(total - p0) : cols;
            in_place = sf__conv_block_in_place(&cv);
            sf__conv_im2col(t->ctx, &cv, sf__im2col_task, cl->rows);
            if (sf_sgemm(t->ctx, 0, 0, cv.cout, cv.np, cl->rows, 1.0f, wr, cl->rows, col, cv.np, 0.0f,
                         in_place ? y->data + (p0 / cv.q_vol) * cv.cout * cv.out_vol + p0 % cv.q_vol : yc,
                         in_place ? (int)cv.out_vol : cv.np) != SF_OK)
                return (sf_tensor *)sf__fail(t, t->ctx->result, "%s", t->ctx->message);
            if (!in_place)
                for (i = 0; i < cv.np; i++) {
                    size_t o = sf__conv_out_index(&cv, cl, p0 + (size_t)i);
                    for (co = 0; co < cv.cout; co++) y->data[o + (size_t)co * cv.out_vol] = yc[(size_t)co * cv.np + i];
                }
        }
    }
    if (b && !sf__conv_uses_direct(&cv))   /* the direct kernels add it as they store */
        for (i = 0; i < cv.n; i++)
            for (co = 0; co < cv.cout; co++) {
                float *py = y->data + ((size_t)i * cv.cout + co) * cv.out_vol, bv = b->data[co];
                size_t v;
                for (v = 0; v < cv.out_vol; v++) py[v] += bv;
            }
    nd = sf__record(t, y, sf__conv_backward, x, w, b);
    if (nd) { nd->i[0] = up; nd->aux = xp; }
    return t->error ? NULL : y;
}

SFDEF sf_tensor *sf_conv3d(sf_tape *t, sf_tensor *x, sf_tensor *w, sf_tensor *b) { return sf__conv_op(t, x, w, b, 0); }
SFDEF sf_tensor *sf_upconv3d(sf_tape *t, sf_tensor *x, sf_tensor *w, sf_tensor *b) { return sf__conv_op(t, x, w, b, 1); }

/* --- 3-D pooling and un-pooling --------------------------------------------------------------- */
/* Tasks own ranges of (sample, channel) planes. */
typedef struct sf__pool_job {
    const float *x, *gy;
    float *y, *gx;
    int32_t *arg;
    int d[3], o[3], kind, n_tasks;   /* kind: 0 max forward, 1 max backward, 2 unpool forward, 3 unpool backward */
    size_t planes;
} sf__pool_job;

#if SF__AVX512
/* One output row of the max pool, 16 outputs at a time: the even and odd columns of the four
   input rows are the eight candidates, taken in the scalar loop's order with its comparison,
   so the values and the argmax are the same. */
static void sf__pool_row512(const float *xp, size_t base, size_t plane2, int in_w, int out_w, float *yp, int32_t *ap)
{
    const __m512i even = _mm512_set_epi32(30, 28, 26, 24, 22, 20, 18, 16, 14, 12, 10, 8, 6, 4, 2, 0);
    const __m512i odd = _mm512_add_epi32(even, _mm512_set1_epi32(1));
    const __m512i lane2 = _mm512_add_epi32(even, _mm512_set1_epi32((int)base));
    int w0, r, c;
    for (w0 = 0; w0 < out_w; w0 += 16) {
        int cnt = out_w - w0 < 16 ? out_w - w0 : 16, nin = 2 * cnt;
        __mmask16 mo = (__mmask16)((1u << cnt) - 1), mlo = (__mmask16)(nin >= 16 ? 0xFFFF : (1u << nin) - 1);
        __mmask16 mhi = (__mmask16)(nin > 16 ? (1u << (nin - 16)) - 1 : 0);
        __m512 bv = _mm512_setzero_ps();
        __m512i bi = _mm512_setzero_si512(), q0 = _mm512_add_epi32(lane2, _mm512_set1_epi32(2 * w0));
        for (r = 0; r < 4; r++) {
            size_t off = (size_t)(r >> 1) * plane2 + (size_t)(r & 1) * (size_t)in_w;
            const float *row = xp + base + off + 2 * (size_t)w0;
            __m512 lo = _mm512_maskz_loadu_ps(mlo, row), hi = _mm512_maskz_loadu_ps(mhi, row + 16);
            for (c = 0; c < 2; c++) {
                __m512 v = _mm512_permutex2var_ps(lo, c ? odd : even, hi);
                __m512i q = _mm512_add_epi32(q0, _mm512_set1_epi32((int)off + c));
                if (r == 0 && c == 0) { bv = v; bi = q; continue; }
                {
                    __mmask16 take = _mm512_cmp_ps_mask(v, bv, _CMP_GT_OQ) |
                                     (_mm512_cmp_ps_mask(v, v, _CMP_UNORD_Q) & _mm512_cmp_ps_mask(bv, bv, _CMP_ORD_Q));
                    bv = _mm512_mask_blend_ps(take, bv, v);
                    bi = _mm512_mask_blend_epi32(take, bi, q);
                }
            }
        }
        _mm512_mask_storeu_ps(yp + w0, mo, bv);
        _mm512_mask_storeu_epi32(ap + w0, mo, bi);
    }
}
#endif

static void sf__pool_task(void *arg, int task)
{
    const sf__pool_job *J = (const sf__pool_job *)arg;
    size_t p0 = J->planes * (size_t)task / (size_t)J->n_tasks, p1 = J->planes * (size_t)(task + 1) / (size_t)J->n_tasks, c;
    size_t in_plane = (size_t)J->d[0] * J->d[1] * J->d[2], out_plane = (size_t)J->o[0] * J->o[1] * J->o[2];
    size_t plane2 = (size_t)J->d[1] * J->d[2];
    int d, h, w;
    for (c = p0; c < p1; c++) {
        if (J->kind == 0) {
            const float *xp = J->x + c * in_plane;
            float *yp = J->y + c * out_plane;
            int32_t *ap = J->arg + c * out_plane;
#if SF__AVX512
            for (d = 0; d < J->o[0]; d++)
                for (h = 0; h < J->o[1]; h++, yp += J->o[2], ap += J->o[2])
                    sf__pool_row512(xp, (size_t)(2 * d) * plane2 + (size_t)(2 * h) * J->d[2], plane2, J->d[2], J->o[2], yp, ap);
            continue;
#endif
            for (d = 0; d < J->o[0]; d++)
                for (h = 0; h < J->o[1]; h++)
                    for (w = 0; w < J->o[2]; w++) {
                        size_t base = (size_t)(2 * d) * plane2 + (size_t)(2 * h) * J->d[2] + (size_t)(2 * w), best = base;
                        int dd, hh, ww;
                        for (dd = 0; dd < 2; dd++)
                            for (hh = 0; hh < 2; hh++)
                                for (ww = 0; ww < 2; ww++) {
                                    size_t q = base + dd * plane2 + (size_t)hh * J->d[2] + (size_t)ww;
                                    /* NaN wins, as in PyTorch: it propagates instead of vanishing */
                                    if (xp[q] > xp[best] || (xp[q] != xp[q] && xp[best] == xp[best])) best = q;
                                }
                        *yp++ = xp[best];
                        *ap++ = (int32_t)best;
                    }
        } else if (J->kind == 1) {
            const float *gy = J->gy + c * out_plane;
            const int32_t *ap = J->arg + c * out_plane;
            float *gx = J->gx + c * in_plane;
            size_t i;
            for (i = 0; i < out_plane; i++) gx[ap[i]] += gy[i];
        } else {
            /* un-pooling: input plane c (d) <-> the corners of output plane c (o = 2d) */
            const float *xp = J->x + c * in_plane, *gy = J->gy ? J->gy + c * out_plane : NULL;
            float *yp = J->y ? J->y + c * out_plane : NULL, *gx = J->gx ? J->gx + c * in_plane : NULL;
            size_t ii = 0;
            if (J->kind == 2) memset(yp, 0, sizeof(float) * out_plane);
            for (d = 0; d < J->d[0]; d++)
                for (h = 0; h < J->d[1]; h++)
                    for (w = 0; w < J->d[2]; w++, ii++) {
                        size_t oi = ((size_t)(2 * d) * J->o[1] + (size_t)(2 * h)) * J->o[2] + (size_t)(2 * w);
                        if (J->kind == 2) yp[oi] = xp[ii];
                        else gx[ii] += gy[oi];
                    }
        }
    }
}

static void sf__pool_run(sf_tape *t, sf__pool_job *J, const sf_tensor *x, const int out[3], int kind)
{
    int a;
    for (a = 0; a < 3; a++) { J->d[a] = x->shape[2 + a]; J->o[a] = out[a]; }
    J->planes = (size_t)x->shape[0] * x->shape[1];
    J->kind = kind;
    J->n_tasks = sf__ew_tasks(t->ctx, x->size) > 1 ? (J->planes < 16 ? (int)J->planes : 16) : 1;
    sf_parallel_run(t->ctx, J->n_tasks, sf__pool_task, J);
}

static void sf__max_pool3d_backward(sf_tape *t, sf__node *nd)
{
    sf__pool_job J;
    memset(&J, 0, sizeof J);
    J.gx = sf__grad(t, nd->in[0]);
    if (!J.gx) return;
    J.gy = nd->out->grad;
    J.arg = (int32_t *)nd->aux;
    sf__pool_run(t, &J, nd->in[0], nd->out->shape + 2, 1);
}

SFDEF sf_tensor *sf_max_pool3d(sf_tape *t, sf_tensor *x)
{
    int shape[5], a;
    sf_tensor *y;
    sf__pool_job J;
    sf__node *nd;
    if (!x) return NULL;
    if (x->ndim != 5 || x->shape[2] < 2 || x->shape[3] < 2 || x->shape[4] < 2) {
        char sx[64];
        return (sf_tensor *)sf__fail(t, SF_ERR_SHAPE, "sf_max_pool3d: input %s is not (N, C, D, H, W) with D, H, W >= 2",
                                     sf_tensor_shape_str(x, sx, sizeof sx));
    }
    shape[0] = x->shape[0]; shape[1] = x->shape[1];
    for (a = 2; a < 5; a++) shape[a] = x->shape[a] / 2;
    y = sf__new(t, 5, shape);
    memset(&J, 0, sizeof J);
    J.arg = (int32_t *)sf__talloc(t, y ? y->size : 1, sizeof(int32_t));
    if (!y || !J.arg) return NULL;
    J.x = x->data;
    J.y = y->data;
    sf__pool_run(t, &J, x, shape + 2, 0);
    nd = sf__record(t, y, sf__max_pool3d_backward, x, NULL, NULL);
    if (nd) nd->aux = J.arg;
    return t->error ? NULL : y;
}

static void sf__unpool3d_backward(sf_tape *t, sf__node *nd)
{
    sf__pool_job J;
    memset(&J, 0, sizeof J);
    J.gx = sf__grad(t, nd->in[0]);
    if (!J.gx) return;
    J.x = nd->in[0]->data;
    J.gy = nd->out->grad;
    sf__pool_run(t, &J, nd->in[0], nd->out->shape + 2, 3);
}

SFDEF sf_tensor *sf_unpool3d(sf_tape *t, sf_tensor *x)
{
    int shape[5], a;
    sf_tensor *y;
    sf__pool_job J;
    if (!x) return NULL;
    if (x->ndim != 5) {
        char sx[64];
        return (sf_tensor *)sf__fail(t, SF_ERR_SHAPE, "sf_unpool3d: input %s is not (N, C, D, H, W)", sf_tensor_shape_str(x, sx, sizeof sx));
    }
    shape[0] = x->shape[0]; shape[1] = x->shape[1];
    for (a = 2; a < 5; a++) {
        if (x->shape[a] > (1 << 29)) return (sf_tensor *)sf__fail(t, SF_ERR_SHAPE, "sf_unpool3d: grid too large");
        shape[a] = 2 * x->shape[a];
    }
    y = sf__new(t, 5, shape);
    if (!y) return NULL;
    memset(&J, 0, sizeof J);
    J.x = x->data;
    J.y = y->data;
    sf__pool_run(t, &J, x, shape + 2, 2);
    sf__record(t, y, sf__unpool3d_backward, x, NULL, NULL);
    return t->error ? NULL : y;
}

/* --- batch normalization ---------------------------------------------------------------------- */
/* Tasks own ranges of channels (every statistic and value of a channel stays in one task). A
   channel's sums run in 16 float lanes, folded into a double every SF__BN_BLOCK values: the
   lanes vectorize, the doubles keep long channels accurate, and the scalar path does the same
   lane arithmetic (multiplies and adds, no fused multiply-add), so both paths give the same
   bits. The optional leaky ReLU is applied in the same pass, and its slope is recomputed from
   x_hat in backward, so the pre-activation is never stored. */
#define SF__BN_BLOCK 1024
typedef struct sf__bn_job {
    const sf_tensor *x, *gamma, *beta, *y;
    sf_tensor *running_mean, *running_var;
    float *stat, *xhat, *gx, *gg, *gb;
    int C, n, training, n_tasks, act;
    size_t inner;
    float momentum, eps, slope;
} sf__bn_job;

/* what the sums need of one channel: its affine map and activation, for the slope of backward */
typedef struct sf__bn_chan { float mean, g, b, slope; int act; } sf__bn_chan;

/* The scalar forms of the activation and of its gradient (dy to dz, from x_hat h), shared by
   the tails of the vector loops and the short-channel path. */
static float sf__bn_act(const sf__bn_chan *ch, float z) { return ch->act && !(z > 0.0f) ? z * ch->slope : z; }
static float sf__bn_dz(const sf__bn_chan *ch, float dy, float h) { return ch->act && !(ch->g * h + ch->b > 0.0f) ? dy * ch->slope : dy; }

/* kind 0: sum of x; 1: sum of (x - mean)^2; 2: sum of dz and of dz x_hat (x = dy, h = x_hat),
   dz the gradient before the activation. Adds to s[0] (and s[1]). For n >= 16 (shorter
   channels take sf__bn_forward_short / sf__bn_backward_short). */
static void sf__bn_sums(const float *x, const float *h, size_t n, const sf__bn_chan *ch, int kind, double *s)
{
    size_t v0, v, l;
    for (v0 = 0; v0 < n; v0 += SF__BN_BLOCK) {
        size_t v1 = v0 + SF__BN_BLOCK < n ? v0 + SF__BN_BLOCK : n;
        float a0[16], a1[16];
#if SF__AVX512
        __m512 s0 = _mm512_setzero_ps(), s1 = s0, mean = _mm512_set1_ps(ch->mean), g = _mm512_set1_ps(ch->g);
        __m512 b = _mm512_set1_ps(ch->b), slope = _mm512_set1_ps(ch->slope), zero = _mm512_setzero_ps();
        for (v = v0; v < v1; v += 16) {
            __mmask16 mk = v1 - v >= 16 ? (__mmask16)0xFFFF : (__mmask16)((1u << (v1 - v)) - 1);
            __m512 xv = _mm512_maskz_loadu_ps(mk, x + v);
            if (kind == 0) s0 = _mm512_add_ps(s0, xv);
            else if (kind == 1) {
                __m512 d = _mm512_maskz_sub_ps(mk, xv, mean);
                s0 = _mm512_add_ps(s0, _mm512_mul_ps(d, d));
            } else {
                __m512 hv = _mm512_maskz_loadu_ps(mk, h + v), dz = xv;
                if (ch->act) {
                    __mmask16 pos = _mm512_cmp_ps_mask(_mm512_add_ps(_mm512_mul_ps(g, hv), b), zero, _CMP_GT_OQ);
                    dz = _mm512_mask_blend_ps(pos, _mm512_mul_ps(xv, slope), xv);
                }
                s0 = _mm512_add_ps(s0, dz);
                s1 = _mm512_add_ps(s1, _mm512_mul_ps(dz, hv));
            }
        }
        _mm512_storeu_ps(a0, s0);
        _mm512_storeu_ps(a1, s1);
#else
        for (l = 0; l < 16; l++) a0[l] = a1[l] = 0.0f;
        for (v = v0; v < v1; v++) {
            float xv = x[v];
            l = (v - v0) & 15;
            if (kind == 0) a0[l] += xv;
            else if (kind == 1) { float d = xv - ch->mean; a0[l] += d * d; }
            else {
                float dz = sf__bn_dz(ch, xv, h[v]);
                a0[l] += dz;
                a1[l] += dz * h[v];
            }
        }
#endif
        for (l = 0; l < 16; l++) { s[0] += a0[l]; if (kind == 2) s[1] += a1[l]; }
    }
}

/* forward: x_hat = (x - mean) istd, y = act(g x_hat + b) */
static void sf__bn_normalize(const float *x, float *xh, float *y, size_t n, const sf__bn_chan *ch, float istd)
{
    size_t v = 0;
#if SF__AVX512
    __m512 mean = _mm512_set1_ps(ch->mean), is = _mm512_set1_ps(istd), g = _mm512_set1_ps(ch->g), b = _mm512_set1_ps(ch->b);
    __m512 slope = _mm512_set1_ps(ch->slope), zero = _mm512_setzero_ps();
    for (; v < n; v += 16) {
        __mmask16 mk = n - v >= 16 ? (__mmask16)0xFFFF : (__mmask16)((1u << (n - v)) - 1);
        __m512 hv = _mm512_mul_ps(_mm512_sub_ps(_mm512_maskz_loadu_ps(mk, x + v), mean), is);
        __m512 z = _mm512_add_ps(_mm512_mul_ps(g, hv), b);
        if (ch->act) z = _mm512_mask_blend_ps(_mm512_cmp_ps_mask(z, zero, _CMP_GT_OQ), _mm512_mul_ps(z, slope), z);
        _mm512_mask_storeu_ps(xh + v, mk, hv);
        _mm512_mask_storeu_ps(y + v, mk, z);
    }
#endif
    for (; v < n; v++) {
        float hv = (x[v] - ch->mean) * istd, z = ch->g * hv + ch->b;
        xh[v] = hv;
        y[v] = sf__bn_act(ch, z);
    }
}

/* backward: gx += k (dz - mdy - x_hat mdyx) */
static void sf__bn_grad_input(const float *dy, const float *xh, float *gx, size_t n, const sf__bn_chan *ch, float k, float mdy, float mdyx)
{
    size_t v = 0;
#if SF__AVX512
    __m512 g = _mm512_set1_ps(ch->g), b = _mm512_set1_ps(ch->b), slope = _mm512_set1_ps(ch->slope), zero = _mm512_setzero_ps();
    __m512 kv = _mm512_set1_ps(k), m1 = _mm512_set1_ps(mdy), m2 = _mm512_set1_ps(mdyx);
    for (; v < n; v += 16) {
        __mmask16 mk = n - v >= 16 ? (__mmask16)0xFFFF : (__mmask16)((1u << (n - v)) - 1);
        __m512 dz = _mm512_maskz_loadu_ps(mk, dy + v), hv = _mm512_maskz_loadu_ps(mk, xh + v);
        if (ch->act) {
            __mmask16 pos = _mm512_cmp_ps_mask(_mm512_add_ps(_mm512_mul_ps(g, hv), b), zero, _CMP_GT_OQ);
            dz = _mm512_mask_blend_ps(pos, _mm512_mul_ps(dz, slope), dz);
        }
        dz = _mm512_mul_ps(kv, _mm512_sub_ps(_mm512_sub_ps(dz, m1), _mm512_mul_ps(hv, m2)));
        _mm512_mask_storeu_ps(gx + v, mk, _mm512_add_ps(_mm512_maskz_loadu_ps(mk, gx + v), dz));
    }
#endif
    for (; v < n; v++) {
        gx[v] += k * (sf__bn_dz(ch, dy[v], xh[v]) - mdy - xh[v] * mdyx);
    }
}

/* Short channels (fewer than 16 values per sample: (N, F) inputs above all): a block of
   channels at a time, the loops running along the contiguous features, each statistic summed
   sample by sample straight into a double, each value given the formulas of
   sf__bn_normalize and sf__bn_grad_input. Per channel and per statistic, calling the channel
   routines once per sample made a (8, 8192) BatchNorm1d forward take 0.92 ms; this takes 0.26. */
#define SF__BN_CB 64
static sf__bn_chan sf__bn_channel(const sf__bn_job *J, int c)
{
    sf__bn_chan ch;
    ch.mean = 0.0f;
    ch.g = J->gamma ? J->gamma->data[c] : 1.0f;
    ch.b = J->beta ? J->beta->data[c] : 0.0f;
    ch.act = J->act; ch.slope = J->slope;
    return ch;
}

#if SF__AVX512
/* (N, C) inputs (inner 1: an FC layer's features), 8 channels a step with the sums in double
   as the scalar path keeps them: the same operations in the same order, so the same bits
   (-std=c99 contracts nothing). The scalar path took 15-20 ns a value at (8, 8192). */
static int sf__bn_forward_rows(const sf__bn_job *J, int c0, int c1)
{
    int C = J->C, n = J->n, i, c, l;
    const float *x = J->x->data;
    __m512d vm = _mm512_set1_pd((double)n);
    for (c = c0; c + 8 <= c1; c += 8) {
        __m256 mean, istd, g = J->gamma ? _mm256_loadu_ps(J->gamma->data + c) : _mm256_set1_ps(1.0f);
        __m256 b = J->beta ? _mm256_loadu_ps(J->beta->data + c) : _mm256_setzero_ps();
        if (J->training) {
            __m512d s = _mm512_setzero_pd(), ss = s, md;
            float sv[8], mv[8];
            for (i = 0; i < n; i++) s = _mm512_add_pd(s, _mm512_cvtps_pd(_mm256_loadu_ps(x + (size_t)i * C + c)));
            mean = _mm512_cvtpd_ps(_mm512_div_pd(s, vm));
            md = _mm512_cvtps_pd(mean);
            for (i = 0; i < n; i++) {
                __m512d d = _mm512_sub_pd(_mm512_cvtps_pd(_mm256_loadu_ps(x + (size_t)i * C + c)), md);
                ss = _mm512_add_pd(ss, _mm512_mul_pd(d, d));
            }
            istd = _mm512_cvtpd_ps(_mm512_div_pd(_mm512_set1_pd(1.0), _mm512_sqrt_pd(_mm512_add_pd(_mm512_div_pd(ss, vm), _mm512_set1_pd((double)J->eps)))));
            _mm256_storeu_ps(mv, mean);
            _mm256_storeu_ps(sv, _mm512_cvtpd_ps(_mm512_div_pd(ss, _mm512_set1_pd((double)(n - 1)))));
            for (l = 0; l < 8; l++) {
                if (J->running_mean) J->running_mean->data[c + l] = (1.0f - J->momentum) * J->running_mean->data[c + l] + J->momentum * mv[l];
                if (J->running_var) J->running_var->data[c + l] = (1.0f - J->momentum) * J->running_var->data[c + l] + J->momentum * sv[l];
            }
        } else {
            __m512d var = _mm512_cvtps_pd(_mm256_loadu_ps(J->running_var->data + c));
            mean = _mm256_loadu_ps(J->running_mean->data + c);
            istd = _mm512_cvtpd_ps(_mm512_div_pd(_mm512_set1_pd(1.0), _mm512_sqrt_pd(_mm512_add_pd(var, _mm512_set1_pd((double)J->eps)))));
        }
        _mm256_storeu_ps(J->stat + c, mean);
        _mm256_storeu_ps(J->stat + C + c, istd);
        for (i = 0; i < n; i++) {
            size_t off = (size_t)i * C + c;
            __m256 h = _mm256_mul_ps(_mm256_sub_ps(_mm256_loadu_ps(x + off), mean), istd);
            __m256 z = _mm256_add_ps(_mm256_mul_ps(g, h), b);
            if (J->act) z = _mm256_blendv_ps(_mm256_mul_ps(z, _mm256_set1_ps(J->slope)), z, _mm256_cmp_ps(z, _mm256_setzero_ps(), _CMP_GT_OQ));
            _mm256_storeu_ps(J->xhat + off, h);
            _mm256_storeu_ps(J->y->data + off, z);
        }
    }
    return c;
}

static int sf__bn_backward_rows(const sf__bn_job *J, int c0, int c1)
{
    int C = J->C, n = J->n, i, c;
    const float *dy = J->y->grad, *xh = J->xhat;
    __m512d vm = _mm512_set1_pd((double)n);
    __m256 slope = _mm256_set1_ps(J->slope), zero = _mm256_setzero_ps();
    for (c = c0; c + 8 <= c1; c += 8) {
        __m256 g = J->gamma ? _mm256_loadu_ps(J->gamma->data + c) : _mm256_set1_ps(1.0f);
        __m256 b = J->beta ? _mm256_loadu_ps(J->beta->data + c) : _mm256_setzero_ps();
        __m512d s0 = _mm512_setzero_pd(), s1 = s0;
#define SF__BN_DZ(off, dz)                                                                                        \
        { __m256 dyv = _mm256_loadu_ps(dy + (off)), hv = _mm256_loadu_ps(xh + (off));                                \
          dz = dyv;                                                                                                 \
          if (J->act) dz = _mm256_blendv_ps(_mm256_mul_ps(dyv, slope), dyv,                                         \
                                            _mm256_cmp_ps(_mm256_add_ps(_mm256_mul_ps(g, hv), b), zero, _CMP_GT_OQ)); }
        for (i = 0; i < n; i++) {
            size_t off = (size_t)i * C + c;
            __m256 dz;
            SF__BN_DZ(off, dz)
            s0 = _mm512_add_pd(s0, _mm512_cvtps_pd(dz));
            s1 = _mm512_add_pd(s1, _mm512_mul_pd(_mm512_cvtps_pd(dz), _mm512_cvtps_pd(_mm256_loadu_ps(xh + off))));
        }
        if (J->gg) _mm256_storeu_ps(J->gg + c, _mm256_add_ps(_mm256_loadu_ps(J->gg + c), _mm512_cvtpd_ps(s1)));
        if (J->gb) _mm256_storeu_ps(J->gb + c, _mm256_add_ps(_mm256_loadu_ps(J->gb + c), _mm512_cvtpd_ps(s0)));
        if (J->gx) {
            __m256 k = _mm256_mul_ps(g, _mm256_loadu_ps(J->stat + C + c));
            __m256 mdy = J->training ? _mm512_cvtpd_ps(_mm512_div_pd(s0, vm)) : zero, mdyx = J->training ? _mm512_cvtpd_ps(_mm512_div_pd(s1, vm)) : zero;
            for (i = 0; i < n; i++) {
                size_t off = (size_t)i * C + c;
                __m256 dz, t;
                SF__BN_DZ(off, dz)
                t = _mm256_sub_ps(_mm256_sub_ps(dz, mdy), _mm256_mul_ps(_mm256_loadu_ps(xh + off), mdyx));
                _mm256_storeu_ps(J->gx + off, _mm256_add_ps(_mm256_loadu_ps(J->gx + off), _mm256_mul_ps(k, t)));
            }
        }
#undef SF__BN_DZ
    }
    return c;
}
#endif

static void sf__bn_forward_short(const sf__bn_job *J, int c0, int c1)
{
    int C = J->C, n = J->n, i, c, cb;
    size_t inner = J->inner, m = (size_t)n * inner, v;
#if SF__AVX512
    if (inner == 1) c0 = sf__bn_forward_rows(J, c0, c1);
#endif
    for (cb = c0; cb < c1; cb += SF__BN_CB) {
        int ce = cb + SF__BN_CB < c1 ? cb + SF__BN_CB : c1;
        double s[SF__BN_CB], ss[SF__BN_CB];
        float mean[SF__BN_CB], istd[SF__BN_CB];
        for (c = cb; c < ce; c++) { s[c - cb] = ss[c - cb] = 0.0; }
        if (J->training) {
            for (i = 0; i < n; i++)
                for (c = cb; c < ce; c++) {
                    const float *xc = J->x->data + ((size_t)i * C + c) * inner;
                    for (v = 0; v < inner; v++) s[c - cb] += xc[v];
                }
            for (c = cb; c < ce; c++) mean[c - cb] = (float)(s[c - cb] / (double)m);
            for (i = 0; i < n; i++)
                for (c = cb; c < ce; c++) {
                    const float *xc = J->x->data + ((size_t)i * C + c) * inner;
                    for (v = 0; v < inner; v++) ss[c - cb] += ((double)xc[v] - mean[c - cb]) * ((double)xc[v] - mean[c - cb]);
                }
        }
        for (c = cb; c < ce; c++) {
            double var;
            if (J->training) {
                var = ss[c - cb] / (double)m;
                if (J->running_mean) J->running_mean->data[c] = (1.0f - J->momentum) * J->running_mean->data[c] + J->momentum * mean[c - cb];
                if (J->running_var) J->running_var->data[c] = (1.0f - J->momentum) * J->running_var->data[c] + J->momentum * (float)(ss[c - cb] / (double)(m - 1));
            } else {
                mean[c - cb] = J->running_mean->data[c];
                var = J->running_var->data[c];
            }
            istd[c - cb] = (float)(1.0 / sqrt(var + J->eps));
            J->stat[c] = mean[c - cb];
            J->stat[C + c] = istd[c - cb];
        }
        for (i = 0; i < n; i++)
            for (c = cb; c < ce; c++) {
                size_t off = ((size_t)i * C + c) * inner;
                sf__bn_chan ch = sf__bn_channel(J, c);
                for (v = 0; v < inner; v++) {
                    float hv = (J->x->data[off + v] - mean[c - cb]) * istd[c - cb];
                    J->xhat[off + v] = hv;
                    J->y->data[off + v] = sf__bn_act(&ch, ch.g * hv + ch.b);
                }
            }
    }
}

static void sf__bn_backward_short(const sf__bn_job *J, int c0, int c1)
{
    int C = J->C, n = J->n, i, c, cb;
    size_t inner = J->inner, m = (size_t)n * inner, v;
    const float *dy = J->y->grad, *xh = J->xhat;
#if SF__AVX512
    if (inner == 1) c0 = sf__bn_backward_rows(J, c0, c1);
#endif
    for (cb = c0; cb < c1; cb += SF__BN_CB) {
        int ce = cb + SF__BN_CB < c1 ? cb + SF__BN_CB : c1;
        double s0[SF__BN_CB], s1[SF__BN_CB];
        for (c = cb; c < ce; c++) s0[c - cb] = s1[c - cb] = 0.0;
        for (i = 0; i < n; i++)
            for (c = cb; c < ce; c++) {
                size_t off = ((size_t)i * C + c) * inner;
                sf__bn_chan ch = sf__bn_channel(J, c);
                for (v = off; v < off + inner; v++) {
                    float dz = sf__bn_dz(&ch, dy[v], xh[v]);
                    s0[c - cb] += dz;
                    s1[c - cb] += (double)dz * xh[v];
                }
            }
        for (c = cb; c < ce; c++) {
            if (J->gg) J->gg[c] += (float)s1[c - cb];
            if (J->gb) J->gb[c] += (float)s0[c - cb];
        }
        if (!J->gx) continue;
        for (i = 0; i < n; i++)
            for (c = cb; c < ce; c++) {
                size_t off = ((size_t)i * C + c) * inner;
                sf__bn_chan ch = sf__bn_channel(J, c);
                float k = ch.g * J->stat[C + c];
                float mdy = J->training ? (float)(s0[c - cb] / (double)m) : 0.0f, mdyx = J->training ? (float)(s1[c - cb] / (double)m) : 0.0f;
                for (v = off; v < off + inner; v++) J->gx[v] += k * (sf__bn_dz(&ch, dy[v], xh[v]) - mdy - xh[v] * mdyx);
            }
    }
}

/* aux: per channel mean and 1/sqrt(var + eps) of the pass, then x_hat (x->size) */
static void sf__bn_backward_task(void *arg, int task)
{
    const sf__bn_job *J = (const sf__bn_job *)arg;
    int C = J->C, n = J->n, i, c, c0 = C * task / J->n_tasks, c1 = C * (task + 1) / J->n_tasks;
    size_t inner = J->inner, m = (size_t)n * inner;
    const float *stat = J->stat, *xhat = J->xhat;
    if (inner < 16) { sf__bn_backward_short(J, c0, c1); return; }
    for (c = c0; c < c1; c++) {
        double s[2] = {0.0, 0.0};
        float istd = stat[C + c];
        sf__bn_chan ch = sf__bn_channel(J, c);
        ch.mean = stat[c];
        for (i = 0; i < n; i++) {
            size_t off = ((size_t)i * C + c) * inner;
            sf__bn_sums(J->y->grad + off, xhat + off, inner, &ch, 2, s);
        }
        if (J->gg) J->gg[c] += (float)s[1];
        if (J->gb) J->gb[c] += (float)s[0];
        if (!J->gx) continue;
        {
            /* training: dx = g istd (dz - mean(dz) - x_hat mean(dz x_hat)); inference: g istd dz */
            float k = ch.g * istd, mdy = J->training ? (float)(s[0] / (double)m) : 0.0f, mdyx = J->training ? (float)(s[1] / (double)m) : 0.0f;
            for (i = 0; i < n; i++) {
                size_t off = ((size_t)i * C + c) * inner;
                sf__bn_grad_input(J->y->grad + off, xhat + off, J->gx + off, inner, &ch, k, mdy, mdyx);
            }
        }
    }
}

static void sf__batchnorm_backward(sf_tape *t, sf__node *nd)
{
    sf__bn_job J;
    sf_tensor *x = nd->in[0];
    memset(&J, 0, sizeof J);
    J.x = x; J.gamma = nd->in[1]; J.beta = nd->in[2]; J.y = nd->out;
    J.gx = sf__grad(t, x); J.gg = sf__grad(t, nd->in[1]); J.gb = sf__grad(t, nd->in[2]);
    J.C = nd->i[0]; J.training = nd->i[1]; J.act = nd->i[2]; J.slope = nd->f[0]; J.n = x->shape[0];
    J.inner = x->size / ((size_t)J.n * (size_t)J.C);
    J.stat = (float *)nd->aux;
    J.xhat = J.stat + 2 * (size_t)J.C;
    J.n_tasks = sf__ew_tasks(t->ctx, x->size) > 1 ? (J.C < 16 ? J.C : 16) : 1;
    sf_parallel_run(t->ctx, J.n_tasks, sf__bn_backward_task, &J);
}

static void sf__bn_forward_task(void *arg, int task)
{
    const sf__bn_job *J = (const sf__bn_job *)arg;
    int C = J->C, n = J->n, i, c, c0 = C * task / J->n_tasks, c1 = C * (task + 1) / J->n_tasks;
    size_t inner = J->inner, m = (size_t)n * inner;
    if (inner < 16) { sf__bn_forward_short(J, c0, c1); return; }
    for (c = c0; c < c1; c++) {
        double mean, var;
        float istd;
        sf__bn_chan ch = sf__bn_channel(J, c);
        if (J->training) {
            double s = 0.0, ss = 0.0;
            ch.mean = 0.0f;
            for (i = 0; i < n; i++) sf__bn_sums(J->x->data + ((size_t)i * C + c) * inner, NULL, inner, &ch, 0, &s);
            mean = s / (double)m;
            ch.mean = (float)mean;
            /* two passes: no cancellation for data far from 0 */
            for (i = 0; i < n; i++) sf__bn_sums(J->x->data + ((size_t)i * C + c) * inner, NULL, inner, &ch, 1, &ss);
            var = ss / (double)m;
            if (J->running_mean) J->running_mean->data[c] = (1.0f - J->momentum) * J->running_mean->data[c] + J->momentum * (float)mean;
            if (J->running_var) J->running_var->data[c] = (1.0f - J->momentum) * J->running_var->data[c] + J->momentum * (float)(ss / (double)(m - 1));
        } else {
            mean = J->running_mean->data[c];
            var = J->running_var->data[c];
        }
        ch.mean = (float)mean;
        istd = (float)(1.0 / sqrt(var + J->eps));
        J->stat[c] = ch.mean;
        J->stat[C + c] = istd;
        for (i = 0; i < n; i++) {
            size_t off = ((size_t)i * C + c) * inner;
            sf__bn_normalize(J->x->data + off, J->xhat + off, J->y->data + off, inner, &ch, istd);
        }
    }
}

SFDEF sf_tensor *sf_batchnorm(sf_tape *t, sf_tensor *x, sf_tensor *gamma, sf_tensor *beta,
                              sf_tensor *running_mean, sf_tensor *running_var, const sf_batchnorm_options *opts)
{
    sf_batchnorm_options o;
    sf_tensor *y;
    sf__bn_job J;
    int C, n;
    size_t inner, m;
    sf__node *nd;
    if (!x) return NULL;
    memset(&o, 0, sizeof o);
    if (opts) o = *opts;
    if (o.momentum == 0.0f) o.momentum = 0.1f;
    else if (o.momentum < 0.0f) o.momentum = 0.0f;
    if (o.eps <= 0.0f) o.eps = 1e-5f;
    C = x->ndim >= 2 ? x->shape[1] : 0;
    if (x->ndim < 2 || C < 1 || x->shape[0] < 1 || (gamma && gamma->size != (size_t)C) || (beta && beta->size != (size_t)C) ||
        (running_mean && running_mean->size != (size_t)C) || (running_var && running_var->size != (size_t)C) ||
        (!o.training && (!running_mean || !running_var))) {
        char sx[64];
        return (sf_tensor *)sf__fail(t, SF_ERR_SHAPE, "sf_batchnorm: input %s is not (N, C, ...) with C-sized gamma/beta/running "
                                     "statistics (inference needs the running statistics)", sf_tensor_shape_str(x, sx, sizeof sx));
    }
    n = x->shape[0];
    inner = x->size / ((size_t)n * (size_t)C);
    m = (size_t)n * inner;
    if (o.training && m < 2)
        return (sf_tensor *)sf__fail(t, SF_ERR_SHAPE, "sf_batchnorm: training needs more than one value per channel (got %lu)", (unsigned long)m);
    y = sf__new_like(t, x);
    memset(&J, 0, sizeof J);
    J.stat = (float *)sf__talloc(t, 2 * (size_t)C + x->size, sizeof(float));
    if (!y || !J.stat) return NULL;
    J.xhat = J.stat + 2 * (size_t)C;
    J.x = x; J.gamma = gamma; J.beta = beta; J.y = y; J.running_mean = running_mean; J.running_var = running_var;
    J.C = C; J.n = n; J.inner = inner; J.training = o.training; J.momentum = o.momentum; J.eps = o.eps;
    J.act = o.leaky_relu != 0; J.slope = o.negative_slope;
    J.n_tasks = sf__ew_tasks(t->ctx, x->size) > 1 ? (C < 16 ? C : 16) : 1;
    sf_parallel_run(t->ctx, J.n_tasks, sf__bn_forward_task, &J);
    nd = sf__record(t, y, sf__batchnorm_backward, x, gamma, beta);
    if (nd) { nd->aux = J.stat; nd->i[0] = C; nd->i[1] = o.training; nd->i[2] = J.act; nd->f[0] = J.slope; }
    return t->error ? NULL : y;
}

/* ============================================================================================== */
/* === layers: FeaStConv, patch pooling ========================================================= */
/* ============================================================================================== */

static sf_result sf__check_graph(sf_context *ctx, const sf_graph *g, int need_weights); /* geodesics section */

/* the index of the lowest set bit of v != 0 (portable: called once per source a block) */
static int sf__ctz64(uint64_t v)
{
    int n = 0;
    if (!(v & 0xFFFFFFFFu)) { n += 32; v >>= 32; }
    if (!(v & 0xFFFFu)) { n += 16; v >>= 16; }
    if (!(v & 0xFFu)) { n += 8; v >>= 8; }
    if (!(v & 0xFu)) { n += 4; v >>= 4; }
    if (!(v & 0x3u)) { n += 2; v >>= 2; }
    return n + !(v & 1u);
}

#define SF__FEAST_MAX_HEADS 64
/* s (forward without a backward) and ds (backward) are formed for a block of nodes at a time,
   of about this many values (more nodes a block at fewer channels: the passes after the product
   read the block from the cache), in whole row blocks (SF__MC) of the product that reads or
   writes it: a part block costs it a whole strip of tiles. ds at 128-128 over blocks of 256
   nodes (4 x 56 + 32) took 20.5 ms, over 224 19.6, and the whole backward over 112 1-2% less
   again; the forward over 1024 nodes (18 x 56 + 16) 24.5 ms, over 56 22.7. */
#define SF__FEAST_BWD_FLOATS (128 * 1152)
#define SF__FEAST_FWD_FLOATS (64 * 1152)

static int sf__feast_block_rows(int mi, int floats)
{
    int rows = floats / mi / SF__MC * SF__MC;
    return rows > SF__MC ? rows : SF__MC;
}
#define SF__FEAST_TASK_ROWS 128  /* at most this many nodes of a block per task (at 2 threads,
                                    splitting blocks of 112 nodes in two tasks gained nothing) */
/* The backward's dW = s^T dy needs all of s. Up to SF__FEAST_KEEP_FLOATS values, or with
   threads, the forward keeps it (one block of all nodes; when large, written with streaming
   stores). Otherwise the backward forms it again from the kept attention, SF__FEAST_DW_ROWS
   nodes at a time (a last chunk up to a quarter longer), for dW's product. Alone, keeping all
   of s (60 MB at 128-128, streamed to DRAM and read back by the forward's product and dW) made
   the forward 2.4-3 ms slower and the backward no faster; at 6-32 (0.7M values, in cache)
   forming it again was 7% slower; chunks of 448 nodes were 0.7-1.2% faster than 1024, 224
   within 1%, 56 2% slower. At 2 threads the chunks' gathers, each a parallel region, made the
   training pass 8-13% slower (32-64 to 128-128; the backward alone 18% at 64-64) in one state
   of this machine, and 1.5-4.6% faster in another. */
#define SF__FEAST_KEEP_FLOATS ((size_t)1 << 20)
#define SF__FEAST_DW_ROWS 448
#define SF__FEAST_CHUNKS 64      /* a fixed split over all nodes: results independent of threads */

typedef struct sf__feast {
    int n, in, out, heads, mi;   /* mi = heads * in */
    const int32_t *eoff, *src;   /* extended rows (self-loop first): slots eoff[i]..eoff[i+1] */
    const float *x, *a, *c;      /* a = x u^T (N, M) */
    float *q;                    /* (slots, M): each slot's attention, kept for the backward */
    int blk0, blk_rows, blk_tasks; /* the block of nodes [blk0, blk0 + blk_rows), its tasks */
    int q_ready;                 /* q is formed (the backward forming s again): skip the attention */
    int s_whole;                 /* s holds all nodes, kept for the backward */
    int stream_s;                /* ... and is large: written past the caches (read again only by dW) */
    int gx_fresh;                /* dx is a new buffer, not yet zeroed */
    int fuse_src;                /* pass A also does pass B's work (see sf__feastconv_backward) */
    float *s;                    /* (blk_rows, M*in): s_i,m = mean over slots of q_ij,m x_j */
    /* backward */
    const float *ds;             /* (blk_rows, M*in) */
    float *da, *dd, *dl, *v, *dc_part, *gx;   /* dl (slots, M); v (block's slots, in): a slot's share of dx;
                                                dc_part (SF__FEAST_CHUNKS, M): each chunk's share of dc */
    /* da (N, M) gathers each node's slots as a source, dd (N, M) as a destination; da - dd is
       the logits' gradient. Kept apart, each is summed in slot order whatever the blocks, so
       the block size does not change the bits and may follow the threads. */
    const int32_t *toff, *teid;  /* transposed: the slots whose source is j, in increasing order */
    int eb0, eb1;                /* the block's slots [eb0, eb1) */
    const int32_t *bsrc;         /* the sources of the block's slots (bsrc_n of them, each once) */
    const int32_t *bpart;        /* pass B's task t takes bsrc[bpart[t], bpart[t + 1]) */
    int bsrc_n;
    int32_t *cur;                /* per source: its first slot in teid not yet summed */
    const float *u;              /* (M, in) */
    float *gu_part;              /* (SF__FEAST_CHUNKS, M, in): each chunk's share of du */
} sf__feast;

#if SF__AVX512
/* Prefetches what node i's slots read, one node ahead: the inputs x_j, scattered over x (MBs
   at 64 channels and more: the gathers stalled on them), and in the backward the slots' rows
   of q and dl (read and written in order, but too sparsely for the hardware to follow: the
   loads of q stalled the backward's pass). */
static void sf__feast_prefetch_node(const sf__feast *F, int i, int backward)
{
    int e, k;
    if (i >= F->n) return;
    for (e = F->eoff[i]; e < F->eoff[i + 1]; e++) {
        const char *xj = (const char *)(F->x + (size_t)F->src[e] * F->in);
        for (k = 0; k < F->in * (int)sizeof(float); k += 64) _mm_prefetch(xj + k, _MM_HINT_T0);
    }
    if (backward && F->fuse_src)   /* the rows of dx and da the slots add to, as scattered */
        for (e = F->eoff[i]; e < F->eoff[i + 1]; e++) {
            if (F->gx) {
                const char *g = (const char *)(F->gx + (size_t)F->src[e] * F->in);
                for (k = 0; k < F->in * (int)sizeof(float); k += 64) _mm_prefetch(g + k, _MM_HINT_T0);
            }
            _mm_prefetch((const char *)(F->da + (size_t)F->src[e] * F->heads), _MM_HINT_T0);
        }
    if (backward) {
        size_t h = (size_t)F->eoff[i] * F->heads, h1 = (size_t)F->eoff[i + 1] * F->heads;
        for (; h < h1 + 15; h += 16) {   /* every line of [h, h1) */
            size_t at = h < h1 ? h : h1 - 1;
            _mm_prefetch((const char *)(F->q + at), _MM_HINT_T0);
            _mm_prefetch((const char *)(F->dl + at), _MM_HINT_T0);
        }
    }
}

/* q = softmax(a_j - a_i + c) for up to 16 heads in one vector (zero beyond the heads) */
static __m512 sf__feast_attention_v(const sf__feast *F, int i, int j)
{
    __mmask16 mk = (__mmask16)((1u << F->heads) - 1);
    __m512 l = _mm512_add_ps(_mm512_sub_ps(_mm512_maskz_loadu_ps(mk, F->a + (size_t)j * F->heads),
                                           _mm512_maskz_loadu_ps(mk, F->a + (size_t)i * F->heads)),
                             _mm512_maskz_loadu_ps(mk, F->c));
    __m512 p;
    l = _mm512_mask_blend_ps(mk, _mm512_set1_ps(-FLT_MAX), l);
    p = _mm512_maskz_mov_ps(mk, sf__v_exp(_mm512_sub_ps(l, sf__v_allmax(l))));
    return _mm512_div_ps(p, sf__v_allsum(p));
}
#endif

/* q (M) = softmax(a_j - a_i + c) */
static void sf__feast_attention(const sf__feast *F, int i, int j, float *q)
{
    const float *ai = F->a + (size_t)i * F->heads, *aj = F->a + (size_t)j * F->heads;
    float mx = -FLT_MAX, s = 0;
    int m;
#if SF__AVX512
    if (F->heads <= 16) {
        _mm512_mask_storeu_ps(q, (__mmask16)((1u << F->heads) - 1), sf__feast_attention_v(F, i, j));
        return;
    }
#endif
    for (m = 0; m < F->heads; m++) { q[m] = aj[m] - ai[m] + F->c[m]; if (q[m] > mx) mx = q[m]; }
    for (m = 0; m < F->heads; m++) { q[m] = sf__expf(q[m] - mx); s += q[m]; }
    s = 1.0f / s;
    for (m = 0; m < F->heads; m++) q[m] *= s;
}

/* s[m*n .. m*n+n) += w[m] x for every head m; for n <= 16 x is loaded once and each head is
   one masked multiply-add (the per-head rows of s are contiguous and short). */
static void sf__axpy_heads(float *s, const float *w, const float *x, int heads, int n)
{
    int m;
#if SF__AVX512
    if (n <= 16) {
        __mmask16 mk = (__mmask16)((1u << n) - 1);
        __m512 xv = _mm512_maskz_loadu_ps(mk, x);
        for (m = 0; m < heads; m++, s += n)
            _mm512_mask_storeu_ps(s, mk, _mm512_fmadd_ps(_mm512_set1_ps(w[m]), xv, _mm512_maskz_loadu_ps(mk, s)));
        return;
    }
#endif
    for (m = 0; m < heads; m++) sf__axpy(s + (size_t)m * n, w[m], x, n);
}

/* d[m] = s[m*n .. m*n+n) . x for every head m */
static void sf__dot_heads(const float *s, const float *x, int heads, int n, float *d)
{
    int m;
    for (m = 0; m < heads; m++) d[m] = sf__dot(s + (size_t)m * n, x, n);
}

#if SF__AVX512
/* Lane m of the result = the sum of the lanes of v[m], for n <= 16 vectors: a transposing tree
   of 2 shuffles and 1 add per pair (15 pairs for 16 vectors, against 4 + 4 per vector for
   sf__v_allsum each). */
static __m512 sf__v_sums(const __m512 *v, int n)
{
    __m512 t[8], u[4], w[2], z, zero = _mm512_setzero_ps();
    int p;
    for (p = 0; p < 8; p++) t[p] = zero;
    for (p = 0; 2 * p < n; p++) {   /* lanes 0-7: vector 2p's halves added, 8-15: vector 2p + 1's */
        __m512 a = v[2 * p], b = 2 * p + 1 < n ? v[2 * p + 1] : zero;
        t[p] = _mm512_add_ps(_mm512_shuffle_f32x4(a, b, _MM_SHUFFLE(1, 0, 1, 0)), _mm512_shuffle_f32x4(a, b, _MM_SHUFFLE(3, 2, 3, 2)));
    }
    for (p = 0; p < 4; p++)   /* 128-bit lane L: four partial sums of vector 4p + L */
        u[p] = 4 * p < n ? _mm512_add_ps(_mm512_shuffle_f32x4(t[2 * p], t[2 * p + 1], _MM_SHUFFLE(2, 0, 2, 0)),
                                         _mm512_shuffle_f32x4(t[2 * p], t[2 * p + 1], _MM_SHUFFLE(3, 1, 3, 1))) : zero;
    for (p = 0; p < 2; p++)   /* lane L: two partials of vector 8p + L, then two of 8p + 4 + L */
        w[p] = 8 * p < n ? _mm512_add_ps(_mm512_shuffle_ps(u[2 * p], u[2 * p + 1], _MM_SHUFFLE(1, 0, 1, 0)),
                                         _mm512_shuffle_ps(u[2 * p], u[2 * p + 1], _MM_SHUFFLE(3, 2, 3, 2))) : zero;
    /* element 4L + q: the sum of vector 4q + L; then into element order */
    z = _mm512_add_ps(_mm512_shuffle_ps(w[0], w[1], _MM_SHUFFLE(2, 0, 2, 0)), _mm512_shuffle_ps(w[0], w[1], _MM_SHUFFLE(3, 1, 3, 1)));
    return _mm512_permutexvar_ps(_mm512_setr_epi32(0, 4, 8, 12, 1, 5, 9, 13, 2, 6, 10, 14, 3, 7, 11, 15), z);
}

/* s_i for heads [m0, m0 + 3) and columns [c0, c0 + 16 NV) of node i: the 3 x NV accumulators
   stay in registers over all slots and each row of s is written once (updating s in memory per
   slot made the aggregation store bound). Written out for NV = 8, 4, 2, 1 by macros: with a
   loop over the vectors GCC keeps the accumulators on the stack. NV = 8 (24 accumulators)
   covers 128 columns a pass: at 128 channels half the passes over a node's slots, and so half
   the per-slot index and attention work, of two passes of 64 (the aggregation at 128-128 took
   3 ms with everything in cache, three times its multiply-adds). A group of fewer than 3 heads
   reads head m0's q for the missing ones, scaled by 0 (no branch per slot); those sums are not
   stored. */
#define SF__REP1(X) X(0)
#define SF__REP2(X) X(0) X(1)
#define SF__REP4(X) X(0) X(1) X(2) X(3)
#define SF__REP8(X) X(0) X(1) X(2) X(3) X(4) X(5) X(6) X(7)
#define SF__GB_DECL(v) __m512 a0##v = _mm512_setzero_ps(), a1##v = a0##v, a2##v = a0##v;
#define SF__GB_FMA(v) { __m512 xv = _mm512_maskz_loadu_ps(mk[v], xj + 16 * (v)); a0##v = _mm512_fmadd_ps(q0, xv, a0##v); \
                        a1##v = _mm512_fmadd_ps(q1, xv, a1##v); a2##v = _mm512_fmadd_ps(q2, xv, a2##v); }
#define SF__GB_FMA_FULL(v) { __m512 xv = _mm512_loadu_ps(xj + 16 * (v)); SF__KEEP(xv); a0##v = _mm512_fmadd_ps(q0, xv, a0##v); \
                             a1##v = _mm512_fmadd_ps(q1, xv, a1##v); a2##v = _mm512_fmadd_ps(q2, xv, a2##v); }
#define SF__GB_STORE(v) { _mm512_mask_storeu_ps(si + 16 * (v), mk[v], a0##v);                                  \
                          if (hb > 1) _mm512_mask_storeu_ps(si + (size_t)F->in + 16 * (v), mk[v], a1##v);     \
                          if (hb > 2) _mm512_mask_storeu_ps(si + 2 * (size_t)F->in + 16 * (v), mk[v], a2##v); }
#define SF__GB_STREAM(v) { _mm512_stream_ps(si + 16 * (v), a0##v);                                           \
                           if (hb > 1) _mm512_stream_ps(si + (size_t)F->in + 16 * (v), a1##v);                \
                           if (hb > 2) _mm512_stream_ps(si + 2 * (size_t)F->in + 16 * (v), a2##v); }
#define SF__GB_SLOTS(REP, FMA)                                                                                   \
    for (e = F->eoff[i]; e < F->eoff[i + 1]; e++) {                                                           \
        const float *xj = F->x + (size_t)F->src[e] * F->in + c0, *qe = F->q + (size_t)e * F->heads + m0;     \
        __m512 q0 = _mm512_set1_ps(qe[0] * inv), q1 = _mm512_set1_ps(qe[o1] * inv1), q2 = _mm512_set1_ps(qe[o2] * inv2); \
        REP(FMA)                                                                                              \
    }
#define SF__GB_FN(name, NV, REP)                                                                              \
static void name(const sf__feast *F, int i, float inv, int m0, int c0, int nc)                               \
{                                                                                                             \
    __mmask16 mk[NV];                                                                                         \
    int e, v, hb = F->heads - m0 < 3 ? F->heads - m0 : 3, o1 = hb > 1, o2 = hb > 2 ? 2 : 0;                   \
    float inv1 = hb > 1 ? inv : 0.0f, inv2 = hb > 2 ? inv : 0.0f;                                             \
    float *si = F->s + (size_t)(i - F->blk0) * F->mi + (size_t)m0 * F->in + c0;                              \
    REP(SF__GB_DECL)                                                                                          \
    for (v = 0; v < NV; v++) mk[v] = sf__mask16(nc - 16 * v);                                                 \
    if (nc == 16 * NV) { SF__GB_SLOTS(REP, SF__GB_FMA_FULL) } else { SF__GB_SLOTS(REP, SF__GB_FMA) }   /* masked loads cost more */ \
    if (F->stream_s && nc == 16 * NV) { REP(SF__GB_STREAM) } else { REP(SF__GB_STORE) }                       \
}
SF__GB_FN(sf__feast_gather8, 8, SF__REP8)
SF__GB_FN(sf__feast_gather4, 4, SF__REP4)
SF__GB_FN(sf__feast_gather2, 2, SF__REP2)
SF__GB_FN(sf__feast_gather1, 1, SF__REP1)
#endif

/* Aggregation first: y_i = b + sum_m W_m s_i,m with s_i,m the attention-weighted mean of the
   neighbors' x_j, so an edge reads x_j (in values) instead of W_m x_j (M * out values), and
   the product with W runs as one matrix multiply per block of nodes. This task: the attention
   and s of its share of the current block. */
static void sf__feast_forward_task(void *arg, int task)
{
    const sf__feast *F = (const sf__feast *)arg;
    int i0 = F->blk0 + (int)((long long)F->blk_rows * task / F->blk_tasks);
    int i1 = F->blk0 + (int)((long long)F->blk_rows * (task + 1) / F->blk_tasks), i, e;
    /* the attention of every slot first: independent softmaxes that overlap in the pipeline */
    for (i = F->q_ready ? i1 : i0; i < i1; i++)
        for (e = F->eoff[i]; e < F->eoff[i + 1]; e++) sf__feast_attention(F, i, F->src[e], F->q + (size_t)e * F->heads);
    for (i = i0; i < i1; i++) {
        float *si = F->s + (size_t)(i - F->blk0) * F->mi, inv = 1.0f / (float)(F->eoff[i + 1] - F->eoff[i]);
        int m, k;
#if SF__AVX512
        if (F->heads <= 16 && F->in <= 16) {
            /* small inputs: q stays a vector and each head accumulates in its own register;
               the short rows of s are written once at the end (updating them in place would
               load what a masked store just wrote, which stalls store forwarding) */
            __mmask16 mk = (__mmask16)((1u << F->in) - 1), mh = (__mmask16)((1u << F->heads) - 1);
            __m512 vinv = _mm512_set1_ps(inv), acc[16];
            for (m = 0; m < F->heads; m++) acc[m] = _mm512_setzero_ps();
            for (e = F->eoff[i]; e < F->eoff[i + 1]; e++) {
                __m512 qv = _mm512_mul_ps(_mm512_maskz_loadu_ps(mh, F->q + (size_t)e * F->heads), vinv);
                __m512 xv = _mm512_maskz_loadu_ps(mk, F->x + (size_t)F->src[e] * F->in);
                for (m = 0; m < F->heads; m++)
                    acc[m] = _mm512_fmadd_ps(_mm512_mask_permutexvar_ps(qv, (__mmask16)0xFFFF, _mm512_set1_epi32(m), qv), xv, acc[m]);
            }
            for (m = 0; m < F->heads; m++) _mm512_mask_storeu_ps(si + (size_t)m * F->in, mk, acc[m]);
            continue;
        }
        sf__feast_prefetch_node(F, i + 1, 0);
        for (m = 0; m < F->heads; m += 3)
            for (k = 0; k < F->in; k += 128) {
                int nc = F->in - k < 128 ? F->in - k : 128;
                if (nc > 64) sf__feast_gather8(F, i, inv, m, k, nc);
                else if (nc > 32) sf__feast_gather4(F, i, inv, m, k, nc);
                else if (nc > 16) sf__feast_gather2(F, i, inv, m, k, nc);
                else sf__feast_gather1(F, i, inv, m, k, nc);
            }
        continue;
#endif
        for (k = 0; k < F->mi; k++) si[k] = 0.0f;
        for (e = F->eoff[i]; e < F->eoff[i + 1]; e++) {
            const float *xj = F->x + (size_t)F->src[e] * F->in, *qe = F->q + (size_t)e * F->heads;
            float q[SF__FEAST_MAX_HEADS];
            for (m = 0; m < F->heads; m++) q[m] = qe[m] * inv;
            sf__axpy_heads(si, q, xj, F->heads, F->in);
        }
    }
#if SF__AVX512
    if (F->stream_s) _mm_sfence();   /* the streaming stores are weakly ordered: done before the task ends */
#endif
}

#if SF__AVX512
/* For two slots s = 0, 1 of one destination: v_s[0..nc) = sum over heads m of q_s[m]
   ds[m * in + ..] for nc <= 16 NV columns, the heads in order: each vector of ds loaded feeds
   both slots, and the 2 NV FMA chains a pass keep the loop off the latency of the chain of 9
   heads; unmasked loads unless the block is short. An odd last slot passes itself twice. And gx[0..nc) +=
   the rows v[teid[k] - base] of the slots [k0, k1) in order, the sums in registers over the slots
   (sf__axpy per slot loaded and stored gx for every one). Written out for NV = 8, 4, 2, 1. */
#define SF__VB_ZERO(u) __m512 r##u = _mm512_setzero_ps(), t##u = r##u;
#define SF__VB_LOADGX(u) __m512 r##u = _mm512_maskz_loadu_ps(mk[u], gx + 16 * (u));
#define SF__VB_STORE(u) _mm512_mask_storeu_ps(dst + 16 * (u), mk[u], r##u);
#define SF__VB_STORE2(u) _mm512_mask_storeu_ps(dst0 + 16 * (u), mk[u], r##u); _mm512_mask_storeu_ps(dst1 + 16 * (u), mk[u], t##u);
#define SF__VB_ADD0(u) _mm512_mask_storeu_ps(dst0 + 16 * (u), mk[u], _mm512_add_ps(_mm512_maskz_loadu_ps(mk[u], dst0 + 16 * (u)), r##u));
#define SF__VB_ADD1(u) _mm512_mask_storeu_ps(dst1 + 16 * (u), mk[u], _mm512_add_ps(_mm512_maskz_loadu_ps(mk[u], dst1 + 16 * (u)), t##u));
#define SF__VB_FN(vname, gname, NV, REP)                                                                     \
static void vname(float *dst0, float *dst1, const float *ds, const float *q0, const float *q1, int heads, int in, int nc, int add) \
{                                                                                                           \
    __mmask16 mk[NV];                                                                                       \
    int u, m;                                                                                               \
    REP(SF__VB_ZERO)                                                                                        \
    for (u = 0; u < NV; u++) mk[u] = sf__mask16(nc - 16 * u);                                               \
    if (nc >= 16 * NV) {                                                                                    \
        for (m = 0; m < heads; m++) {                                                                       \
            const float *d = ds + (size_t)m * in; __m512 qa = _mm512_set1_ps(q0[m]), qb = _mm512_set1_ps(q1[m]); \
            REP(SF__VB_FMA_FULL) }                                                                          \
    } else {                                                                                                \
        for (m = 0; m < heads; m++) {                                                                       \
            const float *d = ds + (size_t)m * in; __m512 qa = _mm512_set1_ps(q0[m]), qb = _mm512_set1_ps(q1[m]); \
            REP(SF__VB_FMA_MASK) }                                                                          \
    }                                                                                                       \
    if (!add) { REP(SF__VB_STORE2) }                                                                        \
    else { REP(SF__VB_ADD0) if (dst1) { REP(SF__VB_ADD1) } }   /* dst0 first: they may be one row */       \
}                                                                                                           \
static void gname(float *gx, const float *v, const int32_t *teid, int base, int k0, int k1, int in, int nc) \
{                                                                                                           \
    __mmask16 mk[NV];                                                                                       \
    float *dst = gx;                                                                                        \
    int u, k;                                                                                               \
    for (u = 0; u < NV; u++) mk[u] = sf__mask16(nc - 16 * u);                                               \
    {                                                                                                       \
        REP(SF__VB_LOADGX)                                                                                  \
        if (nc >= 16 * NV) {                                                                                \
            for (k = k0; k < k1; k++) { const float *d = v + (size_t)(teid[k] - base) * in; REP(SF__VB_ADD_FULL) } \
        } else {                                                                                            \
            for (k = k0; k < k1; k++) { const float *d = v + (size_t)(teid[k] - base) * in; REP(SF__VB_ADD_MASK) } \
        }                                                                                                   \
        REP(SF__VB_STORE)                                                                                   \
    }                                                                                                       \
}
#define SF__VB_FMA_FULL(u) { __m512 l = _mm512_loadu_ps(d + 16 * (u)); SF__KEEP(l); r##u = _mm512_fmadd_ps(qa, l, r##u); t##u = _mm512_fmadd_ps(qb, l, t##u); }
#define SF__VB_FMA_MASK(u) { __m512 l = _mm512_maskz_loadu_ps(mk[u], d + 16 * (u)); SF__KEEP(l); r##u = _mm512_fmadd_ps(qa, l, r##u); t##u = _mm512_fmadd_ps(qb, l, t##u); }
#define SF__VB_ADD_FULL(u) r##u = _mm512_add_ps(r##u, _mm512_loadu_ps(d + 16 * (u)));
#define SF__VB_ADD_MASK(u) r##u = _mm512_add_ps(r##u, _mm512_maskz_loadu_ps(mk[u], d + 16 * (u)));
SF__VB_FN(sf__feast_v8, sf__feast_gx8, 8, SF__REP8)
SF__VB_FN(sf__feast_v4, sf__feast_gx4, 4, SF__REP4)
SF__VB_FN(sf__feast_v2, sf__feast_gx2, 2, SF__REP2)
SF__VB_FN(sf__feast_v1, sf__feast_gx1, 1, SF__REP1)
#undef SF__VB_FN
#undef SF__VB_ZERO
#undef SF__VB_LOADGX
#undef SF__VB_STORE
#undef SF__VB_STORE2
#undef SF__VB_ADD0
#undef SF__VB_ADD1
#undef SF__VB_FMA_FULL
#undef SF__VB_FMA_MASK
#undef SF__VB_ADD_FULL
#undef SF__VB_ADD_MASK

/* v of two slots over all columns, and a source's gx over all columns, by blocks of 128. With
   add, v0 and v1 are rows to add to (v1 NULL: slot 1 repeats slot 0 and is not added). */
static void sf__feast_v_rows(float *v0, float *v1, const float *ds, const float *q0, const float *q1, int heads, int in, int add)
{
    int k;
    for (k = 0; k < in; k += 128) {
        int nc = in - k;
        float *d1 = v1 ? v1 + k : NULL;
        if (nc > 64) sf__feast_v8(v0 + k, d1, ds + k, q0, q1, heads, in, nc, add);
        else if (nc > 32) sf__feast_v4(v0 + k, d1, ds + k, q0, q1, heads, in, nc, add);
        else if (nc > 16) sf__feast_v2(v0 + k, d1, ds + k, q0, q1, heads, in, nc, add);
        else sf__feast_v1(v0 + k, d1, ds + k, q0, q1, heads, in, nc, add);
    }
}

/* Fused pass B: the row of dx that slot e adds to, zeroed at its first slot when dx is new */
static float *sf__feast_gx_row_of(const sf__feast *F, int e)
{
    int j = F->src[e];
    float *gxj = F->gx + (size_t)j * F->in;
    if (F->gx_fresh && F->teid[F->toff[j]] == e) memset(gxj, 0, sizeof(float) * (size_t)F->in);
    return gxj;
}

static void sf__feast_gx_row(float *gx, const float *v, const int32_t *teid, int base, int k0, int k1, int in)
{
    int k;
    for (k = 0; k < in; k += 128) {
        int nc = in - k;
        if (nc > 64) sf__feast_gx8(gx + k, v + k, teid, base, k0, k1, in, nc);
        else if (nc > 32) sf__feast_gx4(gx + k, v + k, teid, base, k0, k1, in, nc);
        else if (nc > 16) sf__feast_gx2(gx + k, v + k, teid, base, k0, k1, in, nc);
        else sf__feast_gx1(gx + k, v + k, teid, base, k0, k1, in, nc);
    }
}

/* The per-head partial sums of dq for two slots with inputs x0, x1 (x1 may repeat x0):
   p_s[m] holds 16 lanes whose sum is ds_i,m . x_s, each lane the chain over the even 16-column
   blocks plus the chain over the odd ones. Heads [m, m + hb) in one pass for both slots: each
   row of ds loaded feeds both slots (4 hb chains in registers), a half of the loads per
   multiply-add of one slot at a time. Written out for 5 and 4 heads a pass (rows past hb
   repeat a valid one: computed, not kept), so that 9 heads take 5 + 4 instead of 4 + 4 + 4.
   Not inlined: inside its caller GCC spilled sums to the stack. */
#define SF__REP5(X) X(0) X(1) X(2) X(3) X(4)
#define SF__DQ_DECL(h) const float *d##h = dsi + (size_t)(hb > (h) ? m + (h) : m) * in;                   \
                       __m512 a##h##0 = _mm512_setzero_ps(), a##h##1 = a##h##0, b##h##0 = a##h##0, b##h##1 = a##h##0;
#define SF__DQ_FMA(h) SF__KEEP(l); SF__KEEP(r);                                                           \
                      a##h##0 = _mm512_fmadd_ps(l, u0, a##h##0); a##h##1 = _mm512_fmadd_ps(r, u1, a##h##1);  \
                      b##h##0 = _mm512_fmadd_ps(l, w0, b##h##0); b##h##1 = _mm512_fmadd_ps(r, w1, b##h##1);
#define SF__DQ_FULL(h) { __m512 l = _mm512_loadu_ps(d##h + k), r = _mm512_loadu_ps(d##h + k + 16); SF__DQ_FMA(h) }
#define SF__DQ_MASK(h) { __m512 l = _mm512_maskz_loadu_ps(k0, d##h + k), r = _mm512_maskz_loadu_ps(k1, d##h + k + 16); SF__DQ_FMA(h) }
#define SF__DQ_OUT(h) if (hb > (h)) { p0[m + (h)] = _mm512_add_ps(a##h##0, a##h##1); p1[m + (h)] = _mm512_add_ps(b##h##0, b##h##1); }
#define SF__DQ_FN(name, REPH)                                                                             \
static SF__NOINLINE void name(const float *dsi, int m, int hb, int in, const float *x0, const float *x1, __m512 *p0, __m512 *p1) \
{                                                                                                         \
    int k;                                                                                                \
    REPH(SF__DQ_DECL)                                                                                     \
    for (k = 0; k + 32 <= in; k += 32) {                                                                  \
        __m512 u0 = _mm512_loadu_ps(x0 + k), u1 = _mm512_loadu_ps(x0 + k + 16);                           \
        __m512 w0 = _mm512_loadu_ps(x1 + k), w1 = _mm512_loadu_ps(x1 + k + 16);                           \
        SF__KEEP(u0); SF__KEEP(u1); SF__KEEP(w0); SF__KEEP(w1);                                           \
        REPH(SF__DQ_FULL)                                                                                 \
    }                                                                                                     \
    if (k < in) {                                                                                         \
        __mmask16 k0 = sf__mask16(in - k), k1 = sf__mask16(in - k - 16);                                  \
        __m512 u0 = _mm512_maskz_loadu_ps(k0, x0 + k), u1 = _mm512_maskz_loadu_ps(k1, x0 + k + 16);       \
        __m512 w0 = _mm512_maskz_loadu_ps(k0, x1 + k), w1 = _mm512_maskz_loadu_ps(k1, x1 + k + 16);       \
        REPH(SF__DQ_MASK)                                                                                 \
    }                                                                                                     \
    REPH(SF__DQ_OUT)                                                                                      \
}
SF__DQ_FN(sf__feast_dq5, SF__REP5)
SF__DQ_FN(sf__feast_dq4, SF__REP4)
#undef SF__DQ_FN
#undef SF__DQ_DECL
#undef SF__DQ_FMA
#undef SF__DQ_FULL
#undef SF__DQ_MASK
#undef SF__DQ_OUT
#undef SF__REP5

/* All heads of the two slots: passes of at most 5 heads, as even as they go (9: 5 + 4) */
static void sf__feast_dq_parts(const float *dsi, int heads, int in, const float *x0, const float *x1, __m512 *p0, __m512 *p1)
{
    int passes = (heads + 4) / 5, m = 0, p;
    for (p = 0; p < passes; p++) {
        int hb = (heads - m + passes - p - 1) / (passes - p);
        if (hb > 4) sf__feast_dq5(dsi, m, hb, in, x0, x1, p0, p1);
        else sf__feast_dq4(dsi, m, hb, in, x0, x1, p0, p1);
        m += hb;
    }
}

/* The slot gradients of destination i for heads <= 16 and in > 16: dq_m = ds_i,m . x_j / deg,
   two slots at a time (sf__feast_dq_parts), then all heads' sums in one vector; v = sum_m q_m
   ds_i,m / deg accumulated over the heads in registers. Returns the sum of the slots' logit
   gradients. */
static __m512 sf__feast_backward_wide(const sf__feast *F, int i)
{
    const float *dsi = F->ds + (size_t)(i - F->blk0) * F->mi;
    const __mmask16 mh = (__mmask16)((1u << F->heads) - 1);
    int e0 = F->eoff[i], e1 = F->eoff[i + 1], c, s, ns, in = F->in, heads = F->heads;
    float inv = 1.0f / (float)(e1 - e0), qs[8][16];
    __m512 vinv = _mm512_set1_ps(inv), dlsum = _mm512_setzero_ps(), part[8][16];
    /* up to 8 slots at a time, each step over all of them: the 8 reductions and softmaxes are
       independent and overlap (one pair at a time, their chains of dependent shuffles were
       exposed) */
    for (c = e0; c < e1; c += 8) {
        ns = e1 - c < 8 ? e1 - c : 8;
        for (s = 0; s < ns; s += 2) {
            int s1 = s + 1 < ns ? s + 1 : s;
            sf__feast_dq_parts(dsi, heads, in, F->x + (size_t)F->src[c + s] * in, F->x + (size_t)F->src[c + s1] * in, part[s], part[s1]);
        }
        for (s = 0; s < ns; s++) {
            __m512 qv = _mm512_maskz_loadu_ps(mh, F->q + (size_t)(c + s) * heads), dqv, dlv;
            dqv = _mm512_mul_ps(sf__v_sums(part[s], heads), vinv);
            dlv = _mm512_maskz_mov_ps(mh, _mm512_mul_ps(qv, _mm512_sub_ps(dqv, sf__v_allsum(_mm512_mul_ps(qv, dqv)))));
            _mm512_mask_storeu_ps(F->dl + (size_t)(c + s) * heads, mh, dlv);
            if (F->fuse_src) {   /* onto da of the source, in slot order as pass B would */
                float *daj = F->da + (size_t)F->src[c + s] * heads;
                _mm512_mask_storeu_ps(daj, mh, _mm512_add_ps(_mm512_maskz_loadu_ps(mh, daj), dlv));
            }
            dlsum = _mm512_add_ps(dlsum, dlv);
            _mm512_storeu_ps(qs[s], _mm512_mul_ps(qv, vinv));
        }
        if (F->gx && F->fuse_src)
            for (s = 0; s < ns; s += 2) {
                int s1 = s + 1 < ns ? s + 1 : s;
                float *g0 = sf__feast_gx_row_of(F, c + s), *g1 = s1 > s ? sf__feast_gx_row_of(F, c + s1) : NULL;
                sf__feast_v_rows(g0, g1, dsi, qs[s], qs[s1], heads, in, 1);
            }
        else if (F->gx)
            for (s = 0; s < ns; s += 2) {
                int s1 = s + 1 < ns ? s + 1 : s;
                sf__feast_v_rows(F->v + (size_t)(c + s - F->eb0) * in, F->v + (size_t)(c + s1 - F->eb0) * in, dsi, qs[s], qs[s1], heads, in, 0);
            }
    }
    return dlsum;
}
#endif

/* Backward pass A, per destination i of the current block of ds: the attention gradients of
   its slots (dl, and their sum dd_i), and each slot's share of dx of its source,
   v = sum_m q_m ds_i,m / deg_i. */
static void sf__feast_backward_dst(void *arg, int task)
{
    sf__feast *F = (sf__feast *)arg;
    int i0 = F->blk0 + (int)((long long)F->blk_rows * task / F->blk_tasks);
    int i1 = F->blk0 + (int)((long long)F->blk_rows * (task + 1) / F->blk_tasks), i, m;
#if SF__AVX512
    if (F->heads <= 16 && F->in > 16) {
        const __mmask16 mh = (__mmask16)((1u << F->heads) - 1);
        for (i = i0; i < i1; i++) {
            sf__feast_prefetch_node(F, i + 1, 1);
            _mm512_mask_storeu_ps(F->dd + (size_t)i * F->heads, mh, sf__feast_backward_wide(F, i));
        }
        return;
    }
    if (F->heads <= 16) {
        /* small inputs: everything of a slot in registers (see the forward) */
        const __mmask16 all = (__mmask16)0xFFFF, mh = (__mmask16)((1u << F->heads) - 1), mk = (__mmask16)((1u << F->in) - 1);
        for (i = i0; i < i1; i++) {
            const float *dsi = F->ds + (size_t)(i - F->blk0) * F->mi;
            float inv = 1.0f / (float)(F->eoff[i + 1] - F->eoff[i]);
            __m512 vinv = _mm512_set1_ps(inv), dav = _mm512_setzero_ps(), dsr[16];
            int e;
            for (m = 0; m < F->heads; m++) dsr[m] = _mm512_maskz_loadu_ps(mk, dsi + (size_t)m * F->in);
            for (e = F->eoff[i]; e < F->eoff[i + 1]; e++) {
                __m512 qv = _mm512_maskz_loadu_ps(mh, F->q + (size_t)e * F->heads);
                __m512 xv = _mm512_maskz_loadu_ps(mk, F->x + (size_t)F->src[e] * F->in), dqv = _mm512_setzero_ps(), dlv;
                for (m = 0; m < F->heads; m++)
                    dqv = _mm512_mask_mov_ps(dqv, (__mmask16)(1u << m), sf__v_allsum(_mm512_mul_ps(dsr[m], xv)));
                dqv = _mm512_mul_ps(dqv, vinv);
                dlv = _mm512_maskz_mov_ps(mh, _mm512_mul_ps(qv, _mm512_sub_ps(dqv, sf__v_allsum(_mm512_mul_ps(qv, dqv)))));
                _mm512_mask_storeu_ps(F->dl + (size_t)e * F->heads, mh, dlv);
                dav = _mm512_add_ps(dav, dlv);
                if (F->gx) {
                    __m512 qs = _mm512_mul_ps(qv, vinv), v = _mm512_setzero_ps();
                    for (m = 0; m < F->heads; m++)
                        v = _mm512_fmadd_ps(_mm512_mask_permutexvar_ps(qs, all, _mm512_set1_epi32(m), qs), dsr[m], v);
                    _mm512_mask_storeu_ps(F->v + (size_t)(e - F->eb0) * F->in, mk, v);
                }
            }
            _mm512_mask_storeu_ps(F->dd + (size_t)i * F->heads, mh, dav);
        }
        return;
    }
#endif
    for (i = i0; i < i1; i++) {
        const float *dsi = F->ds + (size_t)(i - F->blk0) * F->mi;
        float inv = 1.0f / (float)(F->eoff[i + 1] - F->eoff[i]), *ddi = F->dd + (size_t)i * F->heads;
        int e, k;
        for (m = 0; m < F->heads; m++) ddi[m] = 0.0f;
        for (e = F->eoff[i]; e < F->eoff[i + 1]; e++) {
            const float *xj = F->x + (size_t)F->src[e] * F->in, *q = F->q + (size_t)e * F->heads;
            float *dl = F->dl + (size_t)e * F->heads, s = 0;
            sf__dot_heads(dsi, xj, F->heads, F->in, dl);
            for (m = 0; m < F->heads; m++) {
                dl[m] *= inv;                      /* dq_m for now */
                s += q[m] * dl[m];
            }
            for (m = 0; m < F->heads; m++) {
                dl[m] = q[m] * (dl[m] - s);        /* through the softmax */
                ddi[m] += dl[m];
            }
            if (F->gx) {
                float *v = F->v + (size_t)(e - F->eb0) * F->in;
                for (k = 0; k < F->in; k++) v[k] = 0.0f;
                for (m = 0; m < F->heads; m++) sf__axpy(v, q[m] * inv, dsi + (size_t)m * F->in, F->in);
            }
        }
    }
}

/* Backward pass B, after pass A of a block: for each source j of the block's slots, da_j and
   dx_j gain its slots in the block, added one by one onto what the earlier blocks left. Its
   slots of all blocks are one run of teid in increasing order, so a cursor per source finds the
   run of this block; every source sums its slots in the same order for any split into tasks or
   blocks (deterministic). v exists for one block
   of slots only: written and read back from the cache (all of it is 46 MB at 128-128, and
   writing it to DRAM took a third of pass A). */
static void sf__feast_backward_src(void *arg, int task)
{
    sf__feast *F = (sf__feast *)arg;
    int b0 = F->bpart[task], b1 = F->bpart[task + 1], bi;
    for (bi = b0; bi < b1; bi++) {
        int j = F->bsrc[bi], k0 = F->cur[j], k1 = k0, k, m;
        float *daj = F->da + (size_t)j * F->heads, *gxj = F->gx ? F->gx + (size_t)j * F->in : NULL;
        while (k1 < F->toff[j + 1] && F->teid[k1] < F->eb1) k1++;
        F->cur[j] = k1;
        /* a fresh dx is zeroed row by row at its first visit (every node is the source of its
           self-loop), not in a pass of its own over all of dx */
        if (gxj && F->gx_fresh && k0 == F->toff[j]) memset(gxj, 0, sizeof(float) * (size_t)F->in);
#if SF__AVX512
        if (gxj && bi + 4 < b1) {   /* dx rows are scattered over MBs: the loads of them stalled */
            const char *pf = (const char *)(F->gx + (size_t)F->bsrc[bi + 4] * F->in);
            for (k = 0; k < F->in * (int)sizeof(float); k += 64) _mm_prefetch(pf + k, _MM_HINT_T0);
        }
        if (F->heads <= 16) {
            const __mmask16 mh = (__mmask16)((1u << F->heads) - 1);
            __m512 dav = _mm512_maskz_loadu_ps(mh, daj);   /* in slot order onto da: any blocks, the same bits */
            for (k = k0; k < k1; k++) dav = _mm512_add_ps(dav, _mm512_maskz_loadu_ps(mh, F->dl + (size_t)F->teid[k] * F->heads));
            _mm512_mask_storeu_ps(daj, mh, dav);
            if (gxj) sf__feast_gx_row(gxj, F->v, F->teid, F->eb0, k0, k1, F->in);
            continue;
        }
#endif
        for (k = k0; k < k1; k++) {
            const float *dl = F->dl + (size_t)F->teid[k] * F->heads;
            for (m = 0; m < F->heads; m++) daj[m] += dl[m];
        }
        if (gxj)
            for (k = k0; k < k1; k++) sf__axpy(gxj, 1.0f, F->v + (size_t)(F->teid[k] - F->eb0) * F->in, F->in);
    }
}

/* g = da_j - dd_j, the gradient of the logits a_j; dc += dd_j */
static void sf__feast_logit_grad(const sf__feast *F, int j, float *g, float *dc)
{
    const float *daj = F->da + (size_t)j * F->heads, *ddj = F->dd + (size_t)j * F->heads;
    int m;
    for (m = 0; m < F->heads; m++) { g[m] = daj[m] - ddj[m]; dc[m] += ddj[m]; }
}

/* Through a = x u^T, once da and dd are complete: with g_j = da_j - dd_j the gradient of a_j,
   dx_j += sum_m g_j,m u_m and du_m += g_j,m x_j, one pass over x and dx for both (as two
   products, dx and x were each read in a pass of their own, and the product with a depth of 9
   heads was bound by updating dx); and dc, the sum of every slot's logit gradient, is the sum
   of dd, here per fixed chunk. */
static void sf__feast_backward_attn(void *arg, int task)
{
    sf__feast *F = (sf__feast *)arg;
    int j0 = (int)((long long)F->n * task / SF__FEAST_CHUNKS), j1 = (int)((long long)F->n * (task + 1) / SF__FEAST_CHUNKS), j, m;
    float *gup = F->gu_part ? F->gu_part + (size_t)task * F->mi : NULL, *dc = F->dc_part + (size_t)task * F->heads, g[SF__FEAST_MAX_HEADS];
    if (gup) memset(gup, 0, sizeof(float) * (size_t)F->mi);
    for (m = 0; m < F->heads; m++) dc[m] = 0.0f;
#if SF__AVX512
    if (F->heads <= 16 && F->in <= 16) {
        /* short rows: u and the chunk's du in registers (updating rows of a few floats in
           memory, each masked store read back by the next node's load, stalled on forwarding) */
        const __mmask16 mk = (__mmask16)((1u << F->in) - 1);
        __m512 ur[16], gr[16];
        for (m = 0; m < F->heads; m++) { ur[m] = _mm512_maskz_loadu_ps(mk, F->u + (size_t)m * F->in); gr[m] = _mm512_setzero_ps(); }
        for (j = j0; j < j1; j++) {
            __m512 xv = _mm512_maskz_loadu_ps(mk, F->x + (size_t)j * F->in), gv = _mm512_setzero_ps();
            sf__feast_logit_grad(F, j, g, dc);
            for (m = 0; m < F->heads; m++) {
                __m512 d = _mm512_set1_ps(g[m]);
                gv = _mm512_fmadd_ps(d, ur[m], gv);
                gr[m] = _mm512_fmadd_ps(d, xv, gr[m]);
            }
            if (F->gx) {
                float *gxj = F->gx + (size_t)j * F->in;
                _mm512_mask_storeu_ps(gxj, mk, _mm512_add_ps(_mm512_maskz_loadu_ps(mk, gxj), gv));
            }
        }
        if (gup)
            for (m = 0; m < F->heads; m++) _mm512_mask_storeu_ps(gup + (size_t)m * F->in, mk, gr[m]);
        return;
    }
#endif
    for (j = j0; j < j1; j++) {
        const float *xj = F->x + (size_t)j * F->in;
        sf__feast_logit_grad(F, j, g, dc);
        if (F->gx) {
            float *gxj = F->gx + (size_t)j * F->in;
            const float *um = F->u;
            for (m = 0; m + 4 <= F->heads; m += 4, um += 4 * (size_t)F->in)
                sf__axpy4(gxj, g + m, um, um + F->in, um + 2 * (size_t)F->in, um + 3 * (size_t)F->in, F->in);
            for (; m < F->heads; m++, um += F->in) sf__axpy(gxj, g[m], um, F->in);
        }
        if (gup) sf__axpy_heads(gup, g, xj, F->heads, F->in);
    }
}

static void sf__feastconv_backward(sf_tape *t, sf__node *nd)
{
    sf_tensor *x = nd->in[0], *w = nd->in[1], *u = nd->in[2], *y = nd->out;
    sf_tensor **extra = (sf_tensor **)nd->aux;
    sf_tensor *c = extra[0], *b = extra[1];
    sf__feast F = *(const sf__feast *)(extra + 2);
    sf__gemm_job gj;
    int n = F.n, e_total = F.eoff[n], i, k, m, o, n_blocks, blk, max_slots = 0, brows, lo, hi, task;
    float *gw = sf__grad(t, w), *gu = sf__grad(t, u), *gc = sf__grad(t, c), *gb = sf__grad(t, b), *ds, *dw2 = NULL, *wt, *dc_all, *schunk = NULL;
    int32_t *fill, *toff, *teid, *bsrc, *cur, *bpart;
    uint64_t *seen;
    sf_result r = SF_OK;
    F.gx = sf__grad_w(t, x, &F.gx_fresh);
    /* Without threads the tasks run one after another, in order: pass A then visits every
       source's slots in slot order, the order of pass B, and adds each slot's share of dx and
       da as it forms it, the same bits without v or pass B (at 128-128 they cost 2.2-2.5 ms).
       Only the wide AVX-512 path does this; the others keep v. */
#if SF__AVX512
    F.fuse_src = !t->ctx->parallel_for && F.heads <= 16 && F.in > 16;
#endif
    /* threads share out each block: at 2 threads blocks of twice the nodes (224 at 128-128, two
       tasks) were 5% faster than blocks of one task; alone, half was 1-3% faster. Doubled after
       the rounding, so that the product's row blocks split evenly (9 of them at 64-64 left a
       thread idle for one: 4% slower) */
    brows = sf__feast_block_rows(F.mi, SF__FEAST_BWD_FLOATS) * (t->ctx->parallel_for ? 2 : 1);
    n_blocks = (n + brows - 1) / brows;
    ds = (float *)sf__talloc(t, (size_t)(n < brows ? n : brows) * F.mi + 1, sizeof(float));
    wt = (float *)sf__talloc(t, (size_t)F.out * F.mi + 1, sizeof(float));
    F.da = (float *)sf__talloc(t, (size_t)n * F.heads + 1, sizeof(float));
    F.dd = (float *)sf__talloc(t, (size_t)n * F.heads + 1, sizeof(float));   /* every node's, written by pass A */
    F.dl = (float *)sf__talloc(t, (size_t)e_total * F.heads + 1, sizeof(float));
    for (blk = 0; blk < n_blocks; blk++) {
        int i0 = blk * brows, i1 = n - i0 < brows ? n : i0 + brows;
        if (F.eoff[i1] - F.eoff[i0] > max_slots) max_slots = F.eoff[i1] - F.eoff[i0];
    }
    F.v = F.gx && !F.fuse_src ? (float *)sf__talloc(t, (size_t)max_slots * F.in + 1, sizeof(float)) : NULL;
    dc_all = (float *)sf__talloc(t, (size_t)SF__FEAST_CHUNKS * F.heads + 1, sizeof(float));
    fill = (int32_t *)sf__talloc(t, (size_t)n + 1, sizeof(int32_t));
    toff = (int32_t *)sf__talloc(t, (size_t)n + 1, sizeof(int32_t));
    teid = (int32_t *)sf__talloc(t, (size_t)e_total + 1, sizeof(int32_t));
    bsrc = (int32_t *)sf__talloc(t, (size_t)max_slots + 1, sizeof(int32_t));
    cur = (int32_t *)sf__talloc(t, (size_t)n + 1, sizeof(int32_t));
    seen = (uint64_t *)sf__talloc(t, (size_t)n / 64 + 1, sizeof(uint64_t));
    bpart = (int32_t *)sf__talloc(t, (size_t)brows / SF__FEAST_TASK_ROWS + 2, sizeof(int32_t));
    if (gw) dw2 = (float *)sf__talloc(t, (size_t)F.mi * F.out + 1, sizeof(float));
    if (gw && !F.s_whole) schunk = (float *)sf__talloc(t, (size_t)(n < SF__FEAST_DW_ROWS * 5 / 4 ? n : SF__FEAST_DW_ROWS * 5 / 4) * F.mi + 1, sizeof(float));
    F.gu_part = gu ? (float *)sf__talloc(t, (size_t)SF__FEAST_CHUNKS * F.mi + 1, sizeof(float)) : NULL;
    if (t->error) return;
    F.ds = ds; F.toff = toff; F.teid = teid; F.bsrc = bsrc; F.cur = cur; F.bpart = bpart;
    memset(F.da, 0, sizeof(float) * (size_t)n * F.heads);
    /* y = s W2 + b: ds = dy W2^T, dW2 = s^T dy */
    for (m = 0; m < F.heads; m++)               /* W2^T (out, M*in) = W in [o][m][k] order */
        for (o = 0; o < F.out; o++) memcpy(wt + (size_t)o * F.mi + (size_t)m * F.in, w->data + ((size_t)m * F.out + o) * F.in, sizeof(float) * (size_t)F.in);
    if (gb) sf__add_row_sums(gb, y->grad, n, F.out);
    if (r != SF_OK) { sf__fail(t, r, "%s", t->ctx->message); return; }
    /* the slots of every source, in increasing destination order */
    memset(fill, 0, sizeof(int32_t) * ((size_t)n + 1));
    for (k = 0; k < e_total; k++) fill[F.src[k]]++;
    toff[0] = 0;
    for (i = 0; i < n; i++) toff[i + 1] = toff[i] + fill[i];
    memcpy(fill, toff, sizeof(int32_t) * (size_t)n);
    for (k = 0; k < e_total; k++) teid[fill[F.src[k]]++] = k;
    memcpy(cur, toff, sizeof(int32_t) * (size_t)n);
    if (!F.fuse_src) {   /* pass B's lists of sources */
        memset(seen, 0, sizeof(uint64_t) * ((size_t)n / 64 + 1));
        for (i = 0; i < n; i++) fill[i] = -1;   /* now: the last block that listed source i */
        bpart[0] = 0;
    }
    if (gw) {
        /* dW2 = s^T dy (M*in, out), s read in place as the transposed left operand (as
           dW2^T = dy^T s, s has to be packed: 29 against 21 ms at 128-128), over chunks of
           nodes, the forward's s or formed again for the chunk: the same calls, so the same
           sums, either way (whole s and threads, or neither) */
        sf__feast G = F;
        G.q_ready = 1;
        G.s = schunk;
        for (G.blk0 = 0; G.blk0 < n && r == SF_OK; G.blk0 += G.blk_rows) {
            G.blk_rows = n - G.blk0 <= SF__FEAST_DW_ROWS * 5 / 4 ? n - G.blk0 : SF__FEAST_DW_ROWS;
            G.blk_tasks = (G.blk_rows + SF__FEAST_TASK_ROWS - 1) / SF__FEAST_TASK_ROWS;
            if (!F.s_whole) sf_parallel_run(t->ctx, G.blk_tasks, sf__feast_forward_task, &G);
            r = sf_sgemm(t->ctx, 1, 0, F.mi, F.out, G.blk_rows, 1.0f, F.s_whole ? F.s + (size_t)G.blk0 * F.mi : schunk, F.mi,
                         y->grad + (size_t)G.blk0 * F.out, F.out, G.blk0 ? 1.0f : 0.0f, dw2, F.out);
        }
        for (m = 0; m < F.heads && r == SF_OK; m++)   /* head m of W2 (in, out) is W_m (out, in) transposed */
            sf__transpose_into(dw2 + (size_t)m * F.in * F.out, gw + (size_t)m * F.out * F.in, F.in, F.out, 1);
    }
    /* ds block by block: the destination pass reads each block from the cache it was just
       written to (all of ds at once is 60 MB at 128-128, written to and read back from DRAM) */
    if (r == SF_OK) r = sf__gemm_prepare(t->ctx, &gj, F.mi, F.out, wt, F.mi, NULL);
    for (blk = 0; blk < n_blocks && r == SF_OK; blk++) {
        F.blk0 = blk * brows;
        F.blk_rows = n - F.blk0 < brows ? n - F.blk0 : brows;
        r = sf__gemm_apply(t->ctx, &gj, F.blk_rows, y->grad + (size_t)F.blk0 * F.out, F.out, ds, F.mi);
        F.blk_tasks = (F.blk_rows + SF__FEAST_TASK_ROWS - 1) / SF__FEAST_TASK_ROWS;
        F.eb0 = F.eoff[F.blk0]; F.eb1 = F.eoff[F.blk0 + F.blk_rows];
        if (F.fuse_src) {
            if (r == SF_OK) sf_parallel_run(t->ctx, F.blk_tasks, sf__feast_backward_dst, &F);
            continue;
        }
        /* the block's sources, each once, listed by the task of pass A that first reads them
           (so that pass B mostly reads v where it was written: in one list over the block, 2
           threads were 2-3% slower at 128-128) and in increasing order within a task: pass B
           then walks cur, teid, da and dx forwards (in first-seen order its loads of them
           missed the caches: on one thread, before pass A took its work there, pass B took
           3.2-3.7 ms at 128-128, sorted 2.4-2.6) */
        for (F.bsrc_n = 0, task = 0; task < F.blk_tasks; task++) {
            int i0 = F.blk0 + (int)((long long)F.blk_rows * task / F.blk_tasks);
            int i1 = F.blk0 + (int)((long long)F.blk_rows * (task + 1) / F.blk_tasks);
            for (lo = n, hi = 0, k = F.eoff[i0]; k < F.eoff[i1]; k++) {
                int j = F.src[k];
                if (fill[j] == blk) continue;
                fill[j] = blk;
                seen[j >> 6] |= (uint64_t)1 << (j & 63);
                if (j < lo) lo = j;
                if (j > hi) hi = j;
            }
            for (k = lo >> 6; k <= hi >> 6 && lo <= hi; k++)
                for (; seen[k]; seen[k] &= seen[k] - 1) bsrc[F.bsrc_n++] = k * 64 + sf__ctz64(seen[k]);
            bpart[task + 1] = F.bsrc_n;
        }
        if (r != SF_OK) break;
        sf_parallel_run(t->ctx, F.blk_tasks, sf__feast_backward_dst, &F);
        sf_parallel_run(t->ctx, F.blk_tasks, sf__feast_backward_src, &F);
    }
    if (r != SF_OK) { sf__fail(t, r, "%s", t->ctx->message); return; }
    F.u = u->data;
    F.dc_part = dc_all;
    sf_parallel_run(t->ctx, SF__FEAST_CHUNKS, sf__feast_backward_attn, &F);
    if (gc)
        for (k = 0; k < SF__FEAST_CHUNKS; k++)
            for (m = 0; m < F.heads; m++) gc[m] += dc_all[(size_t)k * F.heads + m];
    if (gu)
        for (k = 0; k < SF__FEAST_CHUNKS; k++)
            for (m = 0; m < F.mi; m++) gu[m] += F.gu_part[(size_t)k * F.mi + m];
}

SFDEF sf_tensor *sf_feastconv(sf_tape *t, sf_tensor *x, const sf_graph *g, sf_tensor *w, sf_tensor *u, sf_tensor *c, sf_tensor *b)
{
    sf__feast F;
    sf__gemm_job gj;
    sf_tensor *y, *a, **extra;
    float *s, *w2, *q;
    int32_t *eoff, *src;
    int i, j, m, shape[2], heads, out, n, in, at = 0, need, rows;
    sf__node *nd;
    char sx[64], sw[64];
    if (!x || !w || !u || !c) return NULL;
    if (x->ndim != 2 || w->ndim != 2 || u->ndim != 2 || c->size != (size_t)u->shape[0])
        return (sf_tensor *)sf__fail(t, SF_ERR_SHAPE, "sf_feastconv: needs x (N, in), w (M*out, in), u (M, in), c (M)");
    n = x->shape[0]; in = x->shape[1]; heads = u->shape[0];
    if (heads < 1 || heads > SF__FEAST_MAX_HEADS || w->shape[1] != in || u->shape[1] != in || w->shape[0] % heads)
        return (sf_tensor *)sf__fail(t, SF_ERR_SHAPE, "sf_feastconv: x %s, w %s, %d heads (1 to %d) do not fit",
                                     sf_tensor_shape_str(x, sx, sizeof sx), sf_tensor_shape_str(w, sw, sizeof sw), heads, SF__FEAST_MAX_HEADS);
    out = w->shape[0] / heads;
    if (b && b->size != (size_t)out) return (sf_tensor *)sf__fail(t, SF_ERR_SHAPE, "sf_feastconv: the bias needs %d values", out);
    if (!g || g->n_nodes != n) return (sf_tensor *)sf__fail(t, SF_ERR_SHAPE, "sf_feastconv: the graph has %d nodes, x has %d rows", g ? g->n_nodes : -1, n);
    if (sf__check_graph(t->ctx, g, 0) != SF_OK) return (sf_tensor *)sf__fail(t, t->ctx->result, "%s", t->ctx->message);
    /* extended rows: the self-loop first, then the neighbors without self-loops */
    eoff = sf_tape_ints(t, (size_t)n + 1);
    src = sf_tape_ints(t, (size_t)g->offsets[n] + (size_t)n);
    shape[0] = n; shape[1] = heads;
    a = sf__new(t, 2, shape);
    shape[1] = out;
    y = sf__new(t, 2, shape);
    need = !t->no_grad && (x->requires_grad || w->requires_grad || u->requires_grad || c->requires_grad || (b && b->requires_grad));
    /* s exists for one block of nodes at a time, unless kept for the backward (see
       SF__FEAST_KEEP_FLOATS). Threads share out each block: at 2 threads blocks of 56 nodes
       cost 30-50% in waits and tiny products, so 16 times the nodes then (the bits do not
       depend on the block: every row's sums run in the same order) */
    rows = sf__feast_block_rows(heads * in, SF__FEAST_FWD_FLOATS) * (t->ctx->parallel_for ? 16 : 1);
    if (n < rows || (need && ((size_t)n * heads * in <= SF__FEAST_KEEP_FLOATS || t->ctx->parallel_for))) rows = n;
    s = (float *)sf__talloc(t, (size_t)rows * heads * in + 1, sizeof(float));
    w2 = (float *)sf__talloc(t, (size_t)heads * in * out + 1, sizeof(float));
    q = (float *)sf__talloc(t, ((size_t)g->offsets[n] + (size_t)n) * heads + 1, sizeof(float));
    if (!eoff || !src || !a || !y || !s || !w2 || !q) return NULL;
    for (i = 0; i < n; i++) {
        eoff[i] = at;
        src[at++] = i;
        for (j = g->offsets[i]; j < g->offsets[i + 1]; j++)
            if (g->adj[j] != i) src[at++] = g->adj[j];
    }
    eoff[n] = at;
    for (m = 0; m < heads; m++)                   /* W2 (M*in, out): head m is W_m (out, in) transposed */
        sf__transpose_into(w->data + (size_t)m * out * in, w2 + (size_t)m * in * out, out, in, 0);
    if (sf_sgemm(t->ctx, 0, 1, n, heads, in, 1.0f, x->data, in, u->data, in, 0.0f, a->data, heads) != SF_OK)
        return (sf_tensor *)sf__fail(t, t->ctx->result, "%s", t->ctx->message);
    memset(&F, 0, sizeof F);
    F.n = n; F.in = in; F.out = out; F.heads = heads; F.mi = heads * in;
    F.eoff = eoff; F.src = src; F.x = x->data; F.a = a->data; F.c = c->data; F.s = s; F.q = q; F.s_whole = rows == n;
    /* rows on 64-byte boundaries for the streams need in % 16 == 0 */
    F.stream_s = need && rows == n && in % 16 == 0 && ((uintptr_t)s & 63) == 0 && (size_t)n * F.mi >= ((size_t)2 << 20);
    /* s block by block, each multiplied by W2 while in cache (one block of all nodes when it
       is kept); W2 packed once, the bias added as the product writes y (a pass of its own
       over y cost 0.6 ms at 128-128) */
    if (sf__gemm_prepare(t->ctx, &gj, out, F.mi, w2, out, b ? b->data : NULL) != SF_OK)
        return (sf_tensor *)sf__fail(t, t->ctx->result, "%s", t->ctx->message);
    for (F.blk0 = 0; F.blk0 < n; F.blk0 += rows) {
        F.blk_rows = n - F.blk0 < rows ? n - F.blk0 : rows;
        F.blk_tasks = (F.blk_rows + SF__FEAST_TASK_ROWS - 1) / SF__FEAST_TASK_ROWS;
        sf_parallel_run(t->ctx, F.blk_tasks, sf__feast_forward_task, &F);
        if (sf__gemm_apply(t->ctx, &gj, F.blk_rows, s, F.mi, y->data + (size_t)F.blk0 * out, out) != SF_OK)
            return (sf_tensor *)sf__fail(t, t->ctx->result, "%s", t->ctx->message);
    }
    if (!need) return y;
    /* saved for backward: c, b and the job (its pointers are into the arena) */
    extra = (sf_tensor **)sf__talloc(t, 2 + (sizeof(sf__feast) + sizeof(sf_tensor *) - 1) / sizeof(sf_tensor *), sizeof(sf_tensor *));
    if (!extra) return NULL;
    extra[0] = c;
    extra[1] = b;
    memcpy(extra + 2, &F, sizeof F);
    nd = sf__record(t, y, sf__feastconv_backward, x, w, u);
    if (!nd && (c->requires_grad || (b && b->requires_grad))) {
        /* only c or b need a gradient: record on them, keep x, w, u in their slots */
        nd = sf__record(t, y, sf__feastconv_backward, c, b, NULL);
        if (nd) { nd->in[0] = x; nd->in[1] = w; nd->in[2] = u; }
    }
    if (nd) nd->aux = extra;
    return t->error ? NULL : y;
}

/* --- pair max (pooling) ----------------------------------------------------------------------- */
static void sf__pair_max_backward(sf_tape *t, sf__node *nd)
{
    float *gx = sf__grad(t, nd->in[0]);
    const int32_t *arg = (const int32_t *)nd->aux;
    const float *dy = nd->out->grad;
    size_t row = sf__row_size(nd->in[0]), i, n = nd->out->size;
    if (!gx) return;
    for (i = 0; i < n; i++)
        if (arg[i] >= 0) gx[(size_t)arg[i] * row + i % row] += dy[i];
}

/* out[dst[k]] = max of x[src[k]] (src NULL: k itself), argmax kept; shared by segment max. */
static sf_tensor *sf__pair_max(sf_tape *t, sf_tensor *x, const int32_t *src, const int32_t *dst, int n_pairs, int n_out, const char *who)
{
    sf_tensor *y;
    int32_t *arg;
    sf__node *nd;
    size_t row, j;
    int k;
    if (!x) return NULL;
    if (x->ndim < 1 || n_out < 0 || n_pairs < 0 || (n_pairs && !dst)) return (sf_tensor *)sf__fail(t, SF_ERR_SHAPE, "%s: bad shape or index arrays", who);
    if (!src && n_pairs != x->shape[0]) return (sf_tensor *)sf__fail(t, SF_ERR_SHAPE, "%s: %d segment ids for %d rows", who, n_pairs, x->shape[0]);
    for (k = 0; k < n_pairs; k++) {
        if (dst[k] < 0 || dst[k] >= n_out)
            return (sf_tensor *)sf__fail(t, SF_ERR_RANGE, "%s: destination %d at position %d is outside [0, %d)", who, dst[k], k, n_out);
        if (src && (src[k] < 0 || src[k] >= x->shape[0]))
            return (sf_tensor *)sf__fail(t, SF_ERR_RANGE, "%s: source %d at position %d is outside [0, %d)", who, src[k], k, x->shape[0]);
    }
    y = sf__rows_like(t, x, n_out);
    if (!y) return NULL;
    arg = sf_tape_ints(t, y->size);
    if (!arg) return NULL;
    row = sf__row_size(x);
    for (j = 0; j < y->size; j++) arg[j] = -1;
    for (k = 0; k < n_pairs; k++) {
        int s = src ? src[k] : k;
        const float *px = x->data + (size_t)s * row;
        float *py = y->data + (size_t)dst[k] * row;
        int32_t *pa = arg + (size_t)dst[k] * row;
        for (j = 0; j < row; j++)
            if (pa[j] < 0 || px[j] > py[j]) { py[j] = px[j]; pa[j] = s; }
    }
    for (j = 0; j < y->size; j++)
        if (arg[j] < 0) y->data[j] = 0.0f;
    nd = sf__record(t, y, sf__pair_max_backward, x, NULL, NULL);
    if (nd) nd->aux = arg;
    return t->error ? NULL : y;
}

SFDEF sf_tensor *sf_pair_max(sf_tape *t, sf_tensor *x, const int32_t *src, const int32_t *dst, int n_pairs, int n_out)
{
    if (!src && n_pairs) return (sf_tensor *)sf__fail(t, SF_ERR_INVALID, "sf_pair_max: no source indices");
    return sf__pair_max(t, x, src, dst, n_pairs, n_out, "sf_pair_max");
}

static int sf__level_ok(sf_tape *t, const sf_patch_hierarchy *h, int level, int min_level, const char *who)
{
    if (!h || level < min_level || level >= h->n_levels) {
        sf__fail(t, SF_ERR_RANGE, "%s: level %d is not in [%d, %d)", who, level, min_level, h ? h->n_levels : 0);
        return 0;
    }
    return 1;
}

SFDEF sf_tensor *sf_patch_pool(sf_tape *t, sf_tensor *x, const sf_patch_hierarchy *h, int l)
{
    if (!x || !sf__level_ok(t, h, l, 1, "sf_patch_pool")) return NULL;
    if (x->ndim < 1 || x->shape[0] != h->levels[l - 1].n_patches)
        return (sf_tensor *)sf__fail(t, SF_ERR_SHAPE, "sf_patch_pool: x has %d rows, level %d has %d patches", x->ndim ? x->shape[0] : 0, l - 1, h->levels[l - 1].n_patches);
    return sf__pair_max(t, x, h->levels[l].overlap_fine, h->levels[l].overlap_coarse, h->levels[l].n_overlap, h->levels[l].n_patches, "sf_patch_pool");
}

SFDEF sf_tensor *sf_patch_unpool(sf_tape *t, sf_tensor *x, const sf_patch_hierarchy *h, int l)
{
    if (!x || !sf__level_ok(t, h, l, 1, "sf_patch_unpool")) return NULL;
    if (x->ndim < 1 || x->shape[0] != h->levels[l].n_patches)
        return (sf_tensor *)sf__fail(t, SF_ERR_SHAPE, "sf_patch_unpool: x has %d rows, level %d has %d patches", x->ndim ? x->shape[0] : 0, l, h->levels[l].n_patches);
    return sf__pair_max(t, x, h->levels[l].overlap_coarse, h->levels[l].overlap_fine, h->levels[l].n_overlap, h->levels[l - 1].n_patches, "sf_patch_unpool");
}

SFDEF sf_tensor *sf_pool_vertices(sf_tape *t, sf_tensor *x, const sf_patch_hierarchy *h, int l)
{
    if (!x || !sf__level_ok(t, h, l, 0, "sf_pool_vertices")) return NULL;
    if (x->ndim < 1 || x->shape[0] != h->n_vertices)
        return (sf_tensor *)sf__fail(t, SF_ERR_SHAPE, "sf_pool_vertices: x has %d rows for %d vertices", x->ndim ? x->shape[0] : 0, h->n_vertices);
    return sf__pair_max(t, x, NULL, h->levels[l].patch_of_vertex, h->n_vertices, h->levels[l].n_patches, "sf_pool_vertices");
}

SFDEF sf_tensor *sf_unpool_vertices(sf_tape *t, sf_tensor *x, const sf_patch_hierarchy *h, int l)
{
    if (!x || !sf__level_ok(t, h, l, 0, "sf_unpool_vertices")) return NULL;
    if (x->ndim < 1 || x->shape[0] != h->levels[l].n_patches)
        return (sf_tensor *)sf__fail(t, SF_ERR_SHAPE, "sf_unpool_vertices: x has %d rows, level %d has %d patches", x->ndim ? x->shape[0] : 0, l, h->levels[l].n_patches);
    return sf_gather_rows(t, x, h->levels[l].patch_of_vertex, h->n_vertices);
}

/* ============================================================================================== */
/* === optimizers & checkpoints ================================================================= */
/* ============================================================================================== */

static sf_tensor *sf__params_add(sf_context *ctx, sf_params *ps, const char *name, int ndim, const int *shape, int with_grad);
SFDEF sf_tensor *sf_params_add(sf_context *ctx, sf_params *ps, const char *name, int ndim, const int *shape)
{
    return sf__params_add(ctx, ps, name, ndim, shape, 1);
}
static sf_tensor *sf__params_add(sf_context *ctx, sf_params *ps, const char *name, int ndim, const int *shape, int with_grad)
{
    sf_tensor *t;
    char *nm;
    if (!name || !name[0]) { sf_error(ctx, SF_ERR_INVALID, "sf_params_add: empty name"); return NULL; }
    if (sf_params_find(ps, name)) { sf_error(ctx, SF_ERR_INVALID, "sf_params_add: '%s' already exists", name); return NULL; }
    if (ps->count == ps->cap) {
        int cap = ps->cap ? ps->cap * 2 : 16;
        char **names = (char **)SF_REALLOC(ps->names, sizeof(char *) * (size_t)cap);
        sf_tensor **ts;
        if (!names) { sf_error(ctx, SF_ERR_NOMEM, "sf_params_add: out of memory"); return NULL; }
        ps->names = names;
        ts = (sf_tensor **)SF_REALLOC(ps->tensors, sizeof(sf_tensor *) * (size_t)cap);
        if (!ts) { sf_error(ctx, SF_ERR_NOMEM, "sf_params_add: out of memory"); return NULL; }
        ps->tensors = ts;
        ps->cap = cap;
    }
    nm = sf__strdup(ctx, name);
    if (!nm) return NULL;
    t = sf_tensor_create(ctx, ndim, shape, with_grad);
    if (!t) { SF_FREE(nm); return NULL; }
    ps->names[ps->count] = nm;
    ps->tensors[ps->count] = t;
    ps->count++;
    return t;
}

SFDEF sf_tensor *sf_params_find(const sf_params *ps, const char *name)
{
    int i;
    for (i = 0; i < ps->count; i++)
        if (strcmp(ps->names[i], name) == 0) return ps->tensors[i];
    return NULL;
}

SFDEF void sf_params_zero_grad(sf_params *ps)
{
    int i;
    for (i = 0; i < ps->count; i++) sf_tensor_zero_grad(ps->tensors[i]);
}

SFDEF void sf_params_clear_grad(sf_params *ps)
{
    int i;
    for (i = 0; i < ps->count; i++) {
        sf_tensor *p = ps->tensors[i];
        if (p->grad && !p->grad_spare) { p->grad_spare = p->grad; p->grad = NULL; }
    }
}

SFDEF size_t sf_params_num_values(const sf_params *ps)
{
    size_t n = 0;
    int i;
    for (i = 0; i < ps->count; i++) n += ps->tensors[i]->size;
    return n;
}

SFDEF void sf_params_free(sf_params *ps)
{
    int i;
    for (i = 0; i < ps->count; i++) { SF_FREE(ps->names[i]); sf_tensor_destroy(ps->tensors[i]); }
    SF_FREE(ps->names);
    SF_FREE(ps->tensors);
    memset(ps, 0, sizeof *ps);
}

/* --- initializers ----------------------------------------------------------------------------- */
SFDEF void sf_tensor_fans(const sf_tensor *t, int *fan_in, int *fan_out)
{
    int i, rec = 1;
    if (t->ndim < 2) { *fan_in = *fan_out = (int)t->size; return; }
    for (i = 2; i < t->ndim; i++) rec *= t->shape[i];
    *fan_in = t->shape[1] * rec;
    *fan_out = t->shape[0] * rec;
}

SFDEF void sf_init_constant(sf_tensor *t, float value) { sf_tensor_fill(t, value); }

SFDEF void sf_init_uniform(sf_tensor *t, sf_rng *rng, float lo, float hi)
{
    size_t i;
    for (i = 0; i < t->size; i++) t->data[i] = lo + (hi - lo) * sf_rng_uniform(rng);
}

SFDEF void sf_init_normal(sf_tensor *t, sf_rng *rng, float mean, float stddev)
{
    size_t i;
    /* both values of each Box-Muller pair: half the logarithms of sf_rng_normal */
    for (i = 0; i + 1 < t->size; i += 2) {
        double u1 = 1.0 - sf_rng_uniform_double(rng), u2 = sf_rng_uniform_double(rng), r = sqrt(-2.0 * log(u1));
        t->data[i] = mean + stddev * (float)(r * cos(6.283185307179586 * u2));
        t->data[i + 1] = mean + stddev * (float)(r * sin(6.283185307179586 * u2));
    }
    if (i < t->size) t->data[i] = mean + stddev * sf_rng_normal(rng);
}

SFDEF void sf_init_xavier_uniform(sf_tensor *t, sf_rng *rng)
{
    int fi, fo;
    float a;
    sf_tensor_fans(t, &fi, &fo);
    a = fi + fo > 0 ? sqrtf(6.0f / (float)(fi + fo)) : 0.0f;
    sf_init_uniform(t, rng, -a, a);
}

SFDEF void sf_init_xavier_normal(sf_tensor *t, sf_rng *rng)
{
    int fi, fo;
    sf_tensor_fans(t, &fi, &fo);
    sf_init_normal(t, rng, 0.0f, fi + fo > 0 ? sqrtf(2.0f / (float)(fi + fo)) : 0.0f);
}

SFDEF void sf_init_he_uniform(sf_tensor *t, sf_rng *rng)
{
    int fi, fo;
    float a;
    sf_tensor_fans(t, &fi, &fo);
    a = fi > 0 ? sqrtf(6.0f / (float)fi) : 0.0f;
    sf_init_uniform(t, rng, -a, a);
}

SFDEF void sf_init_he_normal(sf_tensor *t, sf_rng *rng)
{
    int fi, fo;
    sf_tensor_fans(t, &fi, &fo);
    sf_init_normal(t, rng, 0.0f, fi > 0 ? sqrtf(2.0f / (float)fi) : 0.0f);
}

/* --- optimizers ------------------------------------------------------------------------------- */
#ifndef SF_NO_TRAINING
static float sf__opt_default(float v, float def) { return v == 0.0f ? def : (v < 0.0f ? 0.0f : v); }

/* One zeroed state tensor per parameter, named prefix + parameter name. */
static sf_result sf__optimizer_state(sf_context *ctx, sf_optimizer *opt, const char *prefix)
{
    int i;
    char name[512];
    for (i = 0; i < opt->params->count; i++) {
        sf_tensor *p = opt->params->tensors[i], *s;
        if (strlen(prefix) + strlen(opt->params->names[i]) >= sizeof name)
            return sf_error(ctx, SF_ERR_INVALID, "optimizer: parameter name too long");
        strcpy(name, prefix);
        strcat(name, opt->params->names[i]);
        s = sf_params_add(ctx, &opt->state, name, p->ndim, p->shape);
        if (!s) return ctx->result;
        s->requires_grad = 0;
        sf__floats_free(s->grad);
        s->grad = NULL;
    }
    return SF_OK;
}

SFDEF sf_result sf_optimizer_init_adam(sf_context *ctx, sf_optimizer *opt, sf_params *ps, const sf_adam_options *o)
{
    sf_adam_options z;
    sf_result r;
    memset(&z, 0, sizeof z);
    if (!o) o = &z;
    memset(opt, 0, sizeof *opt);
    opt->kind = SF_OPTIM_ADAM;
    opt->ctx = ctx;
    opt->lr = sf__opt_default(o->lr, 1e-3f);
    opt->beta1 = sf__opt_default(o->beta1, 0.9f);
    opt->beta2 = sf__opt_default(o->beta2, 0.999f);
    opt->eps = sf__opt_default(o->eps, 1e-8f);
    opt->weight_decay = sf__opt_default(o->weight_decay, 0.0f);
    opt->decoupled = o->decoupled;
    opt->params = ps;
    if (opt->beta1 >= 1.0f || opt->beta2 >= 1.0f)
        return sf_error(ctx, SF_ERR_RANGE, "sf_optimizer_init_adam: betas must be below 1");
    if ((r = sf__optimizer_state(ctx, opt, "adam.m.")) != SF_OK || (r = sf__optimizer_state(ctx, opt, "adam.v.")) != SF_OK) {
        sf_optimizer_release(opt);
        return r;
    }
    return SF_OK;
}

SFDEF sf_result sf_optimizer_init_sgd(sf_context *ctx, sf_optimizer *opt, sf_params *ps, const sf_sgd_options *o)
{
    sf_sgd_options z;
    sf_result r;
    memset(&z, 0, sizeof z);
    if (!o) o = &z;
    memset(opt, 0, sizeof *opt);
    opt->kind = SF_OPTIM_SGD;
    opt->ctx = ctx;
    opt->lr = sf__opt_default(o->lr, 1e-2f);
    opt->momentum = sf__opt_default(o->momentum, 0.0f);
    opt->weight_decay = sf__opt_default(o->weight_decay, 0.0f);
    opt->nesterov = o->nesterov;
    opt->params = ps;
    if ((r = sf__optimizer_state(ctx, opt, "sgd.momentum.")) != SF_OK) {
        sf_optimizer_release(opt);
        return r;
    }
    return SF_OK;
}

/* One parameter's update, split in chunks: every element is independent, so any split gives
   the same bits. The AVX-512 loop does the scalar loop's operations in its order (multiplies
   and adds, no fused multiply-add), lane by lane. */
typedef struct sf__optim_job {
    const sf_optimizer *opt;
    float *w, *m, *v;
    const float *g;
    size_t n;
    int n_tasks;
    float step_size, inv_sqrt_bc2;
    double sq[16];       /* per task: the sum of the squared gradients it read */
} sf__optim_job;

static void sf__optim_task(void *arg, int task)
{
    const sf__optim_job *J = (const sf__optim_job *)arg;
    const sf_optimizer *opt = J->opt;
    size_t j0 = J->n * (size_t)task / (size_t)J->n_tasks, j1 = J->n * (size_t)(task + 1) / (size_t)J->n_tasks, j = j0;
    float *w = J->w, *m = J->m, *v = J->v, lr = opt->lr, wd = opt->weight_decay;
    const float *g = J->g;
    double sq = 0.0;     /* the squared gradients, summed in passing (a non-finite one shows here) */
    if (opt->kind == SF_OPTIM_ADAM) {
        float b1 = opt->beta1, b2 = opt->beta2, eps = opt->eps, c1 = 1.0f - b1, c2 = 1.0f - b2, ss = J->step_size, ib = J->inv_sqrt_bc2;
#if SF__AVX512
        if (wd == 0.0f) {
            __m512 vb1 = _mm512_set1_ps(b1), vb2 = _mm512_set1_ps(b2), vc1 = _mm512_set1_ps(c1), vc2 = _mm512_set1_ps(c2);
            __m512 vss = _mm512_set1_ps(ss), vib = _mm512_set1_ps(ib), veps = _mm512_set1_ps(eps);
            __m512d sq_lo = _mm512_setzero_pd(), sq_hi = _mm512_setzero_pd();
            for (; j + 16 <= j1; j += 16) {
                __m512 gj = _mm512_loadu_ps(g + j);
                __m512d glo = _mm512_cvtps_pd(_mm512_castps512_ps256(gj));
                __m512d ghi = _mm512_cvtps_pd(_mm256_castpd_ps(_mm512_extractf64x4_pd(_mm512_castps_pd(gj), 1)));
                sq_lo = _mm512_fmadd_pd(glo, glo, sq_lo);
                sq_hi = _mm512_fmadd_pd(ghi, ghi, sq_hi);
                __m512 mj = _mm512_add_ps(_mm512_mul_ps(vb1, _mm512_loadu_ps(m + j)), _mm512_mul_ps(vc1, gj));
                __m512 vj = _mm512_add_ps(_mm512_mul_ps(vb2, _mm512_loadu_ps(v + j)), _mm512_mul_ps(_mm512_mul_ps(vc2, gj), gj));
                __m512 den = _mm512_add_ps(_mm512_mul_ps(_mm512_sqrt_ps(vj), vib), veps);
                _mm512_storeu_ps(m + j, mj);
                _mm512_storeu_ps(v + j, vj);
                _mm512_storeu_ps(w + j, _mm512_sub_ps(_mm512_loadu_ps(w + j), _mm512_div_ps(_mm512_mul_ps(vss, mj), den)));
            }
            sq = _mm512_reduce_add_pd(_mm512_add_pd(sq_lo, sq_hi));
        }
#endif
        for (; j < j1; j++) {
            float gj = g[j];
            sq += (double)gj * gj;
            if (wd != 0.0f) {
                if (opt->decoupled) w[j] -= lr * wd * w[j];
                else gj += wd * w[j];
            }
            m[j] = b1 * m[j] + c1 * gj;
            v[j] = b2 * v[j] + c2 * gj * gj;
            w[j] -= ss * m[j] / (sqrtf(v[j]) * ib + eps);
        }
    } else {
        float mu = opt->momentum;
        for (; j < j1; j++) {
            float gj = g[j] + wd * w[j];
            sq += (double)g[j] * g[j];
            if (mu != 0.0f) {
                m[j] = mu * m[j] + gj;
                gj = opt->nesterov ? gj + mu * m[j] : m[j];
            }
            w[j] -= lr * gj;
        }
    }
    ((sf__optim_job *)arg)->sq[task] = sq;
}

SFDEF void sf_optimizer_step(sf_optimizer *opt)
{
    int i, k, n = opt->params->count;
    opt->step++;
    opt->grad_sq = 0.0;
    for (i = 0; i < n; i++) {
        sf_tensor *p = opt->params->tensors[i];
        sf__optim_job J;
        if (!p->grad) continue;
        memset(&J, 0, sizeof J);
        J.opt = opt;
        J.w = p->data;
        J.g = p->grad;
        J.n = p->size;
        J.m = opt->state.tensors[i]->data;
        if (opt->kind == SF_OPTIM_ADAM) {
            double bc1 = 1.0 - pow(opt->beta1, (double)opt->step), bc2 = 1.0 - pow(opt->beta2, (double)opt->step);
            J.v = opt->state.tensors[n + i]->data;
            J.step_size = (float)(opt->lr / bc1);
            J.inv_sqrt_bc2 = (float)(1.0 / sqrt(bc2));
        }
        J.n_tasks = opt->ctx && opt->ctx->parallel_for && p->size >= ((size_t)1 << 16) ? 16 : 1;
        sf_parallel_run(opt->ctx, J.n_tasks, sf__optim_task, &J);
        for (k = 0; k < J.n_tasks; k++) opt->grad_sq += J.sq[k];
    }
}

SFDEF void sf_optimizer_release(sf_optimizer *opt)
{
    sf_params_free(&opt->state);
    opt->params = NULL;
}

SFDEF float sf_clip_grad_norm(sf_params *ps, float max_norm)
{
    double s = 0, lane[8];
    float norm, coef;
    int i, k;
    size_t j;
    /* eight running sums, so the loop vectorizes (one sum was 24 ms over F1-16's 40M gradients,
       18% of a step; this is bound by memory), added in a fixed order at the end */
    for (k = 0; k < 8; k++) lane[k] = 0.0;
    for (i = 0; i < ps->count; i++) {
        const sf_tensor *p = ps->tensors[i];
        const float *g = p->grad;
        if (!g) continue;
        for (j = 0; j + 8 <= p->size; j += 8)
            for (k = 0; k < 8; k++) lane[k] += (double)g[j + k] * g[j + k];
        for (; j < p->size; j++) lane[j & 7] += (double)g[j] * g[j];
    }
    for (k = 0; k < 8; k++) s += lane[k];
    norm = (float)sqrt(s);
    coef = max_norm / (norm + 1e-6f);
    if (coef < 1.0f)
        for (i = 0; i < ps->count; i++) {
            sf_tensor *p = ps->tensors[i];
            if (p->grad) for (j = 0; j < p->size; j++) p->grad[j] *= coef;
        }
    return norm;
}
#endif /* SF_NO_TRAINING */

SFDEF sf_result sf_lr_schedule_add(sf_context *ctx, sf_lr_schedule *s, int start_epoch, float lr)
{
    if (s->n >= SF_MAX_LR_PIECES) return sf_error(ctx, SF_ERR_RANGE, "sf_lr_schedule_add: at most %d pieces", SF_MAX_LR_PIECES);
    if (s->n && start_epoch <= s->start_epoch[s->n - 1])
        return sf_error(ctx, SF_ERR_INVALID, "sf_lr_schedule_add: start epochs must increase (%d after %d)",
                        start_epoch, s->start_epoch[s->n - 1]);
    s->start_epoch[s->n] = start_epoch;
    s->lr[s->n] = lr;
    s->n++;
    return SF_OK;
}

SFDEF float sf_lr_schedule_at(const sf_lr_schedule *s, int epoch)
{
    int i;
    float lr;
    if (s->n == 0) return 0.0f;
    lr = s->lr[0];
    for (i = 1; i < s->n; i++)
        if (epoch >= s->start_epoch[i]) lr = s->lr[i];
    return lr;
}

/* --- safetensors ------------------------------------------------------------------------------ */
/* switches rather than tables: a table of string pointers would be relocatable data */
SFDEF const char *sf_dtype_name(sf_dtype d)
{
    switch (d) {
    case SF_DTYPE_F32: return "F32";
    case SF_DTYPE_F64: return "F64";
    case SF_DTYPE_F16: return "F16";
    case SF_DTYPE_BF16: return "BF16";
    case SF_DTYPE_I64: return "I64";
    case SF_DTYPE_I32: return "I32";
    case SF_DTYPE_I16: return "I16";
    case SF_DTYPE_I8: return "I8";
    case SF_DTYPE_U8: return "U8";
    case SF_DTYPE_BOOL: return "BOOL";
    case SF_DTYPE_U16: return "U16";
    case SF_DTYPE_U32: return "U32";
    case SF_DTYPE_U64: return "U64";
    default: return "?";
    }
}

SFDEF size_t sf_dtype_size(sf_dtype d)
{
    switch (d) {
    case SF_DTYPE_F64: case SF_DTYPE_I64: case SF_DTYPE_U64: return 8;
    case SF_DTYPE_F32: case SF_DTYPE_I32: case SF_DTYPE_U32: return 4;
    case SF_DTYPE_F16: case SF_DTYPE_BF16: case SF_DTYPE_I16: case SF_DTYPE_U16: return 2;
    case SF_DTYPE_I8: case SF_DTYPE_U8: case SF_DTYPE_BOOL: return 1;
    default: return 0;
    }
}

#define SF__ST_MAX_HEADER ((uint64_t)100 * 1000 * 1000)

/* A strict reader for the JSON subset safetensors headers use. It never recurses: the two
   levels of objects are walked by hand and unknown values are skipped with a bounded stack. */
typedef struct sf__json {
    const char *p, *begin, *end;
    sf_context *ctx;
    sf_result err;
} sf__json;

static int sf__json_fail(sf__json *j, const char *what)
{
    if (j->err == SF_OK) {
        j->err = SF_ERR_FORMAT;
        sf_error(j->ctx, SF_ERR_FORMAT, "safetensors: bad JSON header at byte %lu: %s",
                 (unsigned long)(8 + (j->p - j->begin)), what);
    }
    return 0;
}

static void sf__json_ws(sf__json *j)
{
    while (j->p < j->end && (*j->p == ' ' || *j->p == '\t' || *j->p == '\n' || *j->p == '\r')) j->p++;
}

static int sf__json_peek(sf__json *j, char c)
{
    sf__json_ws(j);
    return j->p < j->end && *j->p == c;
}

static int sf__json_expect(sf__json *j, char c)
{
    char msg[32];
    if (sf__json_peek(j, c)) { j->p++; return 1; }
    snprintf(msg, sizeof msg, "expected '%c'", c);
    return sf__json_fail(j, msg);
}

static int sf__hex4(const char *p, unsigned *v)
{
    int i;
    *v = 0;
    for (i = 0; i < 4; i++) {
        char c = p[i];
        *v <<= 4;
        if (c >= '0' && c <= '9') *v |= (unsigned)(c - '0');
        else if (c >= 'a' && c <= 'f') *v |= (unsigned)(c - 'a' + 10);
        else if (c >= 'A' && c <= 'F') *v |= (unsigned)(c - 'A' + 10);
        else return 0;
    }
    return 1;
}

/* Decodes a string into out (which has room for the raw length: decoding never grows it);
   out NULL just skips. Stores the NUL-terminated result and returns its length + 1, or 0. */
static size_t sf__json_string(sf__json *j, char *out)
{
    size_t n = 0;
    if (!sf__json_expect(j, '"')) return 0;
    while (j->p < j->end && *j->p != '"') {
        unsigned char c = (unsigned char)*j->p++;
        if (c < 0x20) return sf__json_fail(j, "control character in a string");
        if (c == '\\') {
            unsigned u, u2;
            if (j->p >= j->end) break;
            c = (unsigned char)*j->p++;
            switch (c) {
            case '"': case '\\': case '/': break;
            case 'b': c = '\b'; break;
            case 'f': c = '\f'; break;
            case 'n': c = '\n'; break;
            case 'r': c = '\r'; break;
            case 't': c = '\t'; break;
            case 'u':
                if (j->end - j->p < 4 || !sf__hex4(j->p, &u)) return sf__json_fail(j, "bad \\u escape");
                j->p += 4;
                if (u >= 0xD800 && u < 0xDC00) {
                    if (j->end - j->p < 6 || j->p[0] != '\\' || j->p[1] != 'u' || !sf__hex4(j->p + 2, &u2) ||
                        u2 < 0xDC00 || u2 >= 0xE000)
                        return sf__json_fail(j, "unpaired surrogate");
                    j->p += 6;
                    u = 0x10000 + ((u - 0xD800) << 10) + (u2 - 0xDC00);
                } else if (u >= 0xDC00 && u < 0xE000) {
                    return sf__json_fail(j, "unpaired surrogate");
                }
                if (u == 0) return sf__json_fail(j, "NUL in a string");
                if (out) {
                    if (u < 0x80) out[n++] = (char)u;
                    else if (u < 0x800) { out[n++] = (char)(0xC0 | (u >> 6)); out[n++] = (char)(0x80 | (u & 63)); }
                    else if (u < 0x10000) {
                        out[n++] = (char)(0xE0 | (u >> 12)); out[n++] = (char)(0x80 | ((u >> 6) & 63));
                        out[n++] = (char)(0x80 | (u & 63));
                    } else {
                        out[n++] = (char)(0xF0 | (u >> 18)); out[n++] = (char)(0x80 | ((u >> 12) & 63));
                        out[n++] = (char)(0x80 | ((u >> 6) & 63)); out[n++] = (char)(0x80 | (u & 63));
                    }
                } else n++;
                continue;
            default: return sf__json_fail(j, "bad escape");
            }
        }
        if (out) out[n] = (char)c;
        n++;
    }
    if (j->p >= j->end) return sf__json_fail(j, "unterminated string");
    j->p++;
    if (out) out[n] = 0;
    return n + 1;
}

static int sf__json_uint(sf__json *j, uint64_t *v)
{
    uint64_t x = 0;
    const char *start;
    sf__json_ws(j);
    start = j->p;
    while (j->p < j->end && *j->p >= '0' && *j->p <= '9') {
        unsigned d = (unsigned)(*j->p - '0');
        if (x > (UINT64_MAX - d) / 10) return sf__json_fail(j, "integer too large");
        x = x * 10 + d;
        j->p++;
    }
    if (j->p == start) return sf__json_fail(j, "expected a non-negative integer");
    if (j->p - start > 1 && *start == '0') return sf__json_fail(j, "leading zero");
    if (j->p < j->end && (*j->p == '.' || *j->p == 'e' || *j->p == 'E')) return sf__json_fail(j, "expected an integer");
    *v = x;
    return 1;
}

/* Skips any JSON value (for keys we do not know), nesting at most 64 deep, without recursion. */
static int sf__json_skip(sf__json *j)
{
    char stack[64];
    int depth = 0;
    for (;;) {
        sf__json_ws(j);
        if (j->p >= j->end) return sf__json_fail(j, "unexpected end");
        if (*j->p == '{' || *j->p == '[') {
            char open = *j->p++;
            if (depth == (int)sizeof stack) return sf__json_fail(j, "nesting too deep");
            stack[depth++] = open == '{' ? '}' : ']';
            if (sf__json_peek(j, stack[depth - 1])) { j->p++; depth--; goto value_done; }
            if (open == '{' && (!sf__json_string(j, NULL) || !sf__json_expect(j, ':'))) return 0;
            continue;
        } else if (*j->p == '"') {
            if (!sf__json_string(j, NULL)) return 0;
        } else {
            const char *s = j->p;
            while (j->p < j->end && (strchr("+-.0123456789eE", *j->p) || (*j->p >= 'a' && *j->p <= 'z'))) j->p++;
            if (j->p == s) return sf__json_fail(j, "unexpected character");
        }
    value_done:
        if (depth == 0) return 1;
        if (sf__json_peek(j, ',')) {
            j->p++;
            if (stack[depth - 1] == '}' && (!sf__json_string(j, NULL) || !sf__json_expect(j, ':'))) return 0;
            continue;
        }
        if (sf__json_peek(j, stack[depth - 1])) { j->p++; depth--; goto value_done; }
        return sf__json_fail(j, "expected ',' or a closing bracket");
    }
}

static int sf__dtype_from_name(const char *s)
{
    int i;
    for (i = 0; i < SF_DTYPE_COUNT; i++)
        if (strcmp(s, sf_dtype_name((sf_dtype)i)) == 0) return i;
    return -1;
}

typedef struct sf__st_span { uint64_t begin, end; int index; } sf__st_span;

static int sf__span_cmp(const void *a, const void *b)
{
    const sf__st_span *x = (const sf__st_span *)a, *y = (const sf__st_span *)b;
    if (x->begin != y->begin) return x->begin < y->begin ? -1 : 1;
    if (x->end != y->end) return x->end < y->end ? -1 : 1;
    return x->index - y->index;
}

static int sf__name_cmp(const void *a, const void *b)
{
    return strcmp((*(const sf_st_tensor *const *)a)->name, (*(const sf_st_tensor *const *)b)->name);
}

/* Parses one tensor entry {"dtype": .., "shape": [..], "data_offsets": [b, e]} into t. */
static int sf__st_entry(sf__json *j, sf_st_tensor *t, uint64_t *begin, uint64_t *end, char *scratch)
{
    int have_dtype = 0, have_shape = 0, have_offsets = 0;
    if (!sf__json_expect(j, '{')) return 0;
    if (!sf__json_peek(j, '}'))
        for (;;) {
            if (!sf__json_string(j, scratch) || !sf__json_expect(j, ':')) return 0;
            if (strcmp(scratch, "dtype") == 0) {
                int d;
                if (!sf__json_string(j, scratch)) return 0;
                d = sf__dtype_from_name(scratch);
                if (d < 0) {
                    sf_error(j->ctx, SF_ERR_UNSUPPORTED, "safetensors: tensor '%s' has unsupported dtype '%.32s'", t->name, scratch);
                    j->err = SF_ERR_UNSUPPORTED;
                    return 0;
                }
                t->dtype = (sf_dtype)d;
                have_dtype = 1;
            } else if (strcmp(scratch, "shape") == 0) {
                uint64_t numel = 1;
                if (!sf__json_expect(j, '[')) return 0;
                t->ndim = 0;
                if (!sf__json_peek(j, ']'))
                    for (;;) {
                        uint64_t d;
                        if (t->ndim == SF_ST_MAX_DIMS) return sf__json_fail(j, "more than 8 dimensions");
                        if (!sf__json_uint(j, &d)) return 0;
                        if (d > ((uint64_t)1 << 62) || (d && numel > ((uint64_t)1 << 62) / d))
                            return sf__json_fail(j, "shape too large");
                        numel *= d;
                        t->shape[t->ndim++] = (int64_t)d;
                        if (sf__json_peek(j, ',')) { j->p++; continue; }
                        break;
                    }
                if (!sf__json_expect(j, ']')) return 0;
                t->numel = numel;
                have_shape = 1;
            } else if (strcmp(scratch, "data_offsets") == 0) {
                if (!sf__json_expect(j, '[') || !sf__json_uint(j, begin) || !sf__json_expect(j, ',') ||
                    !sf__json_uint(j, end) || !sf__json_expect(j, ']'))
                    return 0;
                have_offsets = 1;
            } else if (!sf__json_skip(j)) {
                return 0;
            }
            if (sf__json_peek(j, ',')) { j->p++; continue; }
            break;
        }
    if (!sf__json_expect(j, '}')) return 0;
    if (!have_dtype || !have_shape || !have_offsets) {
        sf_error(j->ctx, SF_ERR_FORMAT, "safetensors: tensor '%s' lacks %s", t->name,
                 !have_dtype ? "\"dtype\"" : !have_shape ? "\"shape\"" : "\"data_offsets\"");
        j->err = SF_ERR_FORMAT;
        return 0;
    }
    return 1;
}

SFDEF sf_result sf_safetensors_parse(sf_context *ctx, const void *buf, size_t size, sf_safetensors *out)
{
    const unsigned char *b = (const unsigned char *)buf;
    uint64_t hlen = 0, data_size;
    sf__json j;
    char *strings = NULL, *sp, *scratch = NULL;
    sf_st_tensor *ts = NULL;
    sf__st_span *spans = NULL;
    const char **mk = NULL, **mv = NULL;
    int n = 0, cap = 0, nm = 0, mcap = 0, i;
    const unsigned char *data;
    memset(out, 0, sizeof *out);
    if (size < 8) return sf_error(ctx, SF_ERR_FORMAT, "safetensors: %lu bytes, too short for the 8-byte header length", (unsigned long)size);
    for (i = 7; i >= 0; i--) hlen = (hlen << 8) | b[i];
    if (hlen > SF__ST_MAX_HEADER) return sf_error(ctx, SF_ERR_FORMAT, "safetensors: header length %llu exceeds 100 MB", (unsigned long long)hlen);
    if (hlen > size - 8) return sf_error(ctx, SF_ERR_FORMAT, "safetensors: header length %llu runs past the end of the %lu-byte file",
                                         (unsigned long long)hlen, (unsigned long)size);
    data = b + 8 + hlen;
    data_size = size - 8 - hlen;
    /* decoded strings never exceed the header, so one block of hlen + 1 bytes holds them all */
    strings = (char *)sf__alloc(ctx, (size_t)hlen + 1, 1);
    scratch = (char *)sf__alloc(ctx, (size_t)hlen + 1, 1);
    if (!strings || !scratch) goto fail_nomem;
    sp = strings;
    j.begin = j.p = (const char *)b + 8;
    j.end = j.begin + hlen;
    j.ctx = ctx;
    j.err = SF_OK;
    if (!sf__json_expect(&j, '{')) goto fail;
    if (!sf__json_peek(&j, '}'))
        for (;;) {
            size_t klen = sf__json_string(&j, sp);
            if (!klen || !sf__json_expect(&j, ':')) goto fail;
            if (strcmp(sp, "__metadata__") == 0) {
                if (!sf__json_expect(&j, '{')) goto fail;
                if (!sf__json_peek(&j, '}'))
                    for (;;) {
                        size_t l1, l2;
                        char *key = sp;
                        if (nm == mcap) {
                            int c2 = mcap ? mcap * 2 : 8;
                            const char **k2 = (const char **)SF_REALLOC((void *)mk, sizeof(char *) * (size_t)c2), **v2;
                            if (!k2) goto fail_nomem;
                            mk = k2;
                            v2 = (const char **)SF_REALLOC((void *)mv, sizeof(char *) * (size_t)c2);
                            if (!v2) goto fail_nomem;
                            mv = v2;
                            mcap = c2;
                        }
                        l1 = sf__json_string(&j, key);
                        if (!l1 || !sf__json_expect(&j, ':')) goto fail;
                        if (!sf__json_peek(&j, '"')) { sf__json_fail(&j, "metadata values must be strings"); goto fail; }
                        l2 = sf__json_string(&j, key + l1);
                        if (!l2) goto fail;
                        mk[nm] = key;
                        mv[nm] = key + l1;
                        nm++;
                        sp += l1 + l2;
                        if (sf__json_peek(&j, ',')) { j.p++; continue; }
                        break;
                    }
                if (!sf__json_expect(&j, '}')) goto fail;
            } else {
                uint64_t begin = 0, end = 0;
                if (n == cap) {
                    int c2 = cap ? cap * 2 : 16;
                    sf_st_tensor *t2 = (sf_st_tensor *)SF_REALLOC(ts, sizeof(sf_st_tensor) * (size_t)c2);
                    sf__st_span *s2;
                    if (!t2) goto fail_nomem;
                    ts = t2;
                    s2 = (sf__st_span *)SF_REALLOC(spans, sizeof(sf__st_span) * (size_t)c2);
                    if (!s2) goto fail_nomem;
                    spans = s2;
                    cap = c2;
                }
                memset(&ts[n], 0, sizeof ts[n]);
                ts[n].name = sp;
                sp += klen;
                if (!sf__st_entry(&j, &ts[n], &begin, &end, scratch)) goto fail;
                if (begin > end || end > data_size) {
                    sf_error(ctx, SF_ERR_FORMAT, "safetensors: tensor '%s' has data_offsets [%llu, %llu] outside the %llu-byte buffer",
                             ts[n].name, (unsigned long long)begin, (unsigned long long)end, (unsigned long long)data_size);
                    goto fail_keep;
                }
                if (ts[n].numel > UINT64_MAX / 8 || end - begin != ts[n].numel * sf_dtype_size(ts[n].dtype)) {
                    sf_error(ctx, SF_ERR_FORMAT, "safetensors: tensor '%s' has %llu bytes, its shape and dtype need %llu",
                             ts[n].name, (unsigned long long)(end - begin), (unsigned long long)(ts[n].numel * sf_dtype_size(ts[n].dtype)));
                    goto fail_keep;
                }
                ts[n].data = data + begin;
                ts[n].nbytes = (size_t)(end - begin);
                spans[n].begin = begin;
                spans[n].end = end;
                spans[n].index = n;
                n++;
            }
            if (sf__json_peek(&j, ',')) { j.p++; continue; }
            break;
        }
    if (!sf__json_expect(&j, '}')) goto fail;
    sf__json_ws(&j);
    if (j.p != j.end) { sf__json_fail(&j, "trailing bytes after the header object"); goto fail; }
    /* the buffer must be covered exactly: sorted spans touch end to begin */
    if (n) {
        uint64_t at = 0;
        qsort(spans, (size_t)n, sizeof *spans, sf__span_cmp);
        for (i = 0; i < n; i++) {
            if (spans[i].begin != at) {
                sf_error(ctx, SF_ERR_FORMAT, "safetensors: tensor '%s' %s at byte %llu of the buffer",
                         ts[spans[i].index].name, spans[i].begin < at ? "overlaps another" : "leaves a hole before it",
                         (unsigned long long)spans[i].begin);
                goto fail_keep;
            }
            at = spans[i].end;
        }
        if (at != data_size) {
            sf_error(ctx, SF_ERR_FORMAT, "safetensors: %llu bytes after the last tensor", (unsigned long long)(data_size - at));
            goto fail_keep;
        }
        /* unique names (reuse the span array's memory for the sort by name) */
        {
            const sf_st_tensor **by_name = (const sf_st_tensor **)SF_MALLOC(sizeof(void *) * (size_t)n);
            if (!by_name) goto fail_nomem;
            for (i = 0; i < n; i++) by_name[i] = &ts[i];
            qsort((void *)by_name, (size_t)n, sizeof *by_name, sf__name_cmp);
            for (i = 1; i < n; i++)
                if (strcmp(by_name[i]->name, by_name[i - 1]->name) == 0) {
                    sf_error(ctx, SF_ERR_FORMAT, "safetensors: tensor '%s' appears twice", by_name[i]->name);
                    SF_FREE((void *)by_name);
                    goto fail_keep;
                }
            SF_FREE((void *)by_name);
        }
    } else if (data_size != 0) {
        sf_error(ctx, SF_ERR_FORMAT, "safetensors: %llu data bytes but no tensors", (unsigned long long)data_size);
        goto fail_keep;
    }
    SF_FREE(spans);
    SF_FREE(scratch);
    out->n_tensors = n;
    out->tensors = ts;
    out->n_meta = nm;
    out->meta_keys = mk;
    out->meta_values = mv;
    out->strings = strings;
    return SF_OK;
fail_nomem:
    sf_error(ctx, SF_ERR_NOMEM, "safetensors: out of memory");
    goto fail_keep;
fail:
    if (j.err == SF_OK) sf_error(ctx, SF_ERR_FORMAT, "safetensors: bad header");
fail_keep:
    SF_FREE(strings);
    SF_FREE(scratch);
    SF_FREE(ts);
    SF_FREE(spans);
    SF_FREE((void *)mk);
    SF_FREE((void *)mv);
    return ctx->result != SF_OK ? ctx->result : SF_ERR_FORMAT;
}

SFDEF void sf_safetensors_free(sf_safetensors *st)
{
    SF_FREE(st->tensors);
    SF_FREE((void *)st->meta_keys);
    SF_FREE((void *)st->meta_values);
    SF_FREE(st->strings);
    SF_FREE(st->owned);
    memset(st, 0, sizeof *st);
}

SFDEF const sf_st_tensor *sf_safetensors_find(const sf_safetensors *st, const char *name)
{
    int i;
    for (i = 0; i < st->n_tensors; i++)
        if (strcmp(st->tensors[i].name, name) == 0) return &st->tensors[i];
    return NULL;
}

SFDEF const char *sf_safetensors_meta(const sf_safetensors *st, const char *key)
{
    int i;
    for (i = 0; i < st->n_meta; i++)
        if (strcmp(st->meta_keys[i], key) == 0) return st->meta_values[i];
    return NULL;
}

static uint64_t sf__le(const unsigned char *p, int bytes)
{
    uint64_t v = 0;
    int i;
    for (i = bytes - 1; i >= 0; i--) v = (v << 8) | p[i];
    return v;
}

static float sf__half_to_float(unsigned h)
{
    unsigned sign = (h >> 15) & 1, e = (h >> 10) & 31, m = h & 1023;
    float v;
    if (e == 0) v = ldexpf((float)m, -24);
    else if (e == 31) v = m ? NAN : INFINITY;
    else v = ldexpf((float)(m | 1024), (int)e - 25);
    return sign ? -v : v;
}

static float sf__bits_to_float(uint32_t u)
{
    float f;
    memcpy(&f, &u, 4);
    return f;
}

SFDEF sf_result sf_safetensors_read_f32(sf_context *ctx, const sf_st_tensor *t, float *dst, size_t count)
{
    size_t i, es = sf_dtype_size(t->dtype);
    const unsigned char *p = t->data;
    if (count != t->numel)
        return sf_error(ctx, SF_ERR_SHAPE, "safetensors: tensor '%s' has %llu values, %lu requested",
                        t->name, (unsigned long long)t->numel, (unsigned long)count);
    for (i = 0; i < count; i++, p += es) {
        uint64_t u = sf__le(p, (int)es);
        float v;
        switch (t->dtype) {
        case SF_DTYPE_F32: v = sf__bits_to_float((uint32_t)u); break;
        case SF_DTYPE_F64: { double d; memcpy(&d, &u, 8); v = (float)d; break; }
        case SF_DTYPE_F16: v = sf__half_to_float((unsigned)u); break;
        case SF_DTYPE_BF16: v = sf__bits_to_float((uint32_t)u << 16); break;
        case SF_DTYPE_I64: v = (float)(int64_t)u; break;
        case SF_DTYPE_I32: v = (float)(int32_t)(uint32_t)u; break;
        case SF_DTYPE_I16: v = (float)(int16_t)(uint16_t)u; break;
        case SF_DTYPE_I8: v = (float)(int8_t)(uint8_t)u; break;
        default: v = (float)u; break; /* unsigned and bool */
        }
        dst[i] = v;
    }
    return SF_OK;
}

/* A growable byte string for building headers. */
typedef struct sf__str { char *s; size_t len, cap; int failed; } sf__str;

static void sf__str_put(sf__str *b, const char *s, size_t n)
{
    if (b->failed) return;
    if (b->len + n + 1 > b->cap) {
        size_t cap = b->cap ? b->cap : 256;
        char *p;
        while (cap < b->len + n + 1) cap *= 2;
        p = (char *)SF_REALLOC(b->s, cap);
        if (!p) { b->failed = 1; return; }
        b->s = p;
        b->cap = cap;
    }
    memcpy(b->s + b->len, s, n);
    b->len += n;
    b->s[b->len] = 0;
}
static void sf__str_cat(sf__str *b, const char *s) { sf__str_put(b, s, strlen(s)); }
static void sf__str_json(sf__str *b, const char *s)
{
    sf__str_put(b, "\"", 1);
    for (; *s; s++) {
        unsigned char c = (unsigned char)*s;
        char esc[8];
        if (c == '"' || c == '\\') { esc[0] = '\\'; esc[1] = (char)c; sf__str_put(b, esc, 2); }
        else if (c < 0x20) { snprintf(esc, sizeof esc, "\\u%04x", c); sf__str_put(b, esc, 6); }
        else sf__str_put(b, (const char *)&c, 1);
    }
    sf__str_put(b, "\"", 1);
}

static int sf__is_little_endian(void)
{
    uint32_t one = 1;
    unsigned char c;
    memcpy(&c, &one, 1);
    return c == 1;
}

/* item i of either kind of list (the float32 one when given), as a typed item */
static sf_st_write_typed sf__st_item(const sf_st_write_item *f32, const sf_st_write_typed *typed, int i)
{
    sf_st_write_typed t;
    if (!f32) return typed[i];
    t.name = f32[i].name; t.dtype = SF_DTYPE_F32; t.data = f32[i].data; t.ndim = f32[i].ndim; t.shape = f32[i].shape;
    return t;
}

static sf_result sf__st_write(sf_context *ctx, sf_write_fn fn, void *user, const sf_st_write_item *f32,
                              const sf_st_write_typed *typed, int n_items, const char *const *meta, int n_meta)
{
    sf__str h;
    uint64_t offset = 0, hlen;
    unsigned char len8[8];
    char num[64];
    int i, d;
    memset(&h, 0, sizeof h);
    sf__str_cat(&h, "{");
    if (n_meta > 0) {
        sf__str_cat(&h, "\"__metadata__\":{");
        for (i = 0; i < n_meta; i++) {
            if (i) sf__str_cat(&h, ",");
            sf__str_json(&h, meta[2 * i]);
            sf__str_cat(&h, ":");
            sf__str_json(&h, meta[2 * i + 1]);
        }
        sf__str_cat(&h, "}");
    }
    for (i = 0; i < n_items; i++) {
        sf_st_write_typed item = sf__st_item(f32, typed, i), *it = &item;
        uint64_t numel = 1;
        if (!it->name || strcmp(it->name, "__metadata__") == 0 || it->ndim < 0 || it->ndim > SF_ST_MAX_DIMS) {
            SF_FREE(h.s);
            return sf_error(ctx, SF_ERR_INVALID, "safetensors: item %d has a bad name or rank", i);
        }
        if (n_meta > 0 || i) sf__str_cat(&h, ",");
        sf__str_json(&h, it->name);
        {
            sf_dtype dt = it->dtype;
            size_t es;
            if ((int)dt < 0 || dt >= SF_DTYPE_COUNT) {
                SF_FREE(h.s);
                return sf_error(ctx, SF_ERR_INVALID, "safetensors: item '%s' has dtype %d", it->name, (int)dt);
            }
            es = sf_dtype_size(dt);
            sf__str_cat(&h, ":{\"dtype\":\"");
            sf__str_cat(&h, sf_dtype_name(dt));
            sf__str_cat(&h, "\",\"shape\":[");
            for (d = 0; d < it->ndim; d++) {
                snprintf(num, sizeof num, d ? ",%d" : "%d", it->shape[d]);
                sf__str_cat(&h, num);
                numel *= (uint64_t)it->shape[d];
            }
            snprintf(num, sizeof num, "],\"data_offsets\":[%llu,%llu]}", (unsigned long long)offset,
                     (unsigned long long)(offset + numel * es));
            sf__str_cat(&h, num);
            offset += numel * es;
        }
    }
    sf__str_cat(&h, "}");
    while (!h.failed && h.len % 8) sf__str_cat(&h, " "); /* data starts 8-byte aligned */
    if (h.failed) { SF_FREE(h.s); return sf_error(ctx, SF_ERR_NOMEM, "safetensors: out of memory for the header"); }
    hlen = h.len;
    for (i = 0; i < 8; i++) len8[i] = (unsigned char)(hlen >> (8 * i));
    if (fn(user, len8, 8) || fn(user, h.s, h.len)) { SF_FREE(h.s); return sf_error(ctx, SF_ERR_IO, "safetensors: write failed"); }
    SF_FREE(h.s);
    for (i = 0; i < n_items; i++) {
        sf_st_write_typed item = sf__st_item(f32, typed, i), *it = &item;
        size_t numel = 1, done = 0;
        for (d = 0; d < it->ndim; d++) numel *= (size_t)it->shape[d];
        {
            size_t es = sf_dtype_size(it->dtype), q;
            const unsigned char *src = (const unsigned char *)it->data;
            if (sf__is_little_endian() || es == 1) {
                if (numel && fn(user, src, numel * es)) return sf_error(ctx, SF_ERR_IO, "safetensors: write failed");
            } else {
                unsigned char chunk[4096];
                while (done < numel) {
                    size_t m = (numel - done) * es < sizeof chunk ? numel - done : sizeof chunk / es, b;
                    for (q = 0; q < m; q++)
                        for (b = 0; b < es; b++) chunk[q * es + b] = src[(done + q) * es + (es - 1 - b)];
                    if (fn(user, chunk, m * es)) return sf_error(ctx, SF_ERR_IO, "safetensors: write failed");
                    done += m;
                }
            }
        }
    }
    return SF_OK;
}

SFDEF sf_result sf_safetensors_write_to_func(sf_context *ctx, sf_write_fn fn, void *user,
                                             const sf_st_write_item *items, int n_items,
                                             const char *const *meta, int n_meta)
{
    static const sf_st_write_item none[1] = {{NULL, NULL, 0, NULL}};
    if (n_items > 0 && !items) return sf_error(ctx, SF_ERR_INVALID, "safetensors: NULL items");
    return sf__st_write(ctx, fn, user, items ? items : none, NULL, n_items, meta, n_meta);
}

SFDEF sf_result sf_safetensors_write_typed_to_func(sf_context *ctx, sf_write_fn fn, void *user,
                                                   const sf_st_write_typed *items, int n_items,
                                                   const char *const *meta, int n_meta)
{
    if (n_items > 0 && !items) return sf_error(ctx, SF_ERR_INVALID, "safetensors: NULL items");
    return sf__st_write(ctx, fn, user, NULL, items, n_items, meta, n_meta);
}

/* --- checkpoints ------------------------------------------------------------------------------ */
static const char *sf__optim_kind_name(sf_optimizer_kind k) { return k == SF_OPTIM_ADAM ? "adam" : "sgd"; }

SFDEF sf_result sf_checkpoint_save_to_func(sf_context *ctx, sf_write_fn fn, void *user, const sf_params *ps,
                                           const sf_optimizer *opt, const char *const *meta, int n_meta)
{
    int n_state = opt ? opt->state.count : 0, n_items = ps->count + n_state, i, nm = 0;
    sf_st_write_item *items;
    const char **kv;
    char vals[9][40];
    sf_result r;
    if (n_meta < 0 || (n_meta && !meta)) return sf_error(ctx, SF_ERR_INVALID, "sf_checkpoint_save: bad metadata");
    items = (sf_st_write_item *)sf__alloc(ctx, (size_t)n_items + 1, sizeof *items);
    kv = (const char **)sf__alloc(ctx, 2 * ((size_t)n_meta + 16), sizeof(char *));
    if (!items || !kv) { SF_FREE(items); SF_FREE((void *)kv); return SF_ERR_NOMEM; }
    for (i = 0; i < n_items; i++) {
        const sf_params *src = i < ps->count ? ps : &opt->state;
        int k = i < ps->count ? i : i - ps->count;
        items[i].name = src->names[k];
        items[i].data = src->tensors[k]->data;
        items[i].ndim = src->tensors[k]->ndim;
        items[i].shape = src->tensors[k]->shape;
    }
    for (i = 0; i < n_meta; i++) { kv[2 * nm] = meta[2 * i]; kv[2 * nm + 1] = meta[2 * i + 1]; nm++; }
    kv[2 * nm] = "shapeflow.version"; kv[2 * nm + 1] = SF_VERSION; nm++;
    if (opt) {
        const char *keys[8] = {"optim.step", "optim.lr", "optim.beta1", "optim.beta2", "optim.eps",
                               "optim.weight_decay", "optim.momentum", "optim.flags"};
        snprintf(vals[0], sizeof vals[0], "%lld", (long long)opt->step);
        snprintf(vals[1], sizeof vals[1], "%.9g", opt->lr);
        snprintf(vals[2], sizeof vals[2], "%.9g", opt->beta1);
        snprintf(vals[3], sizeof vals[3], "%.9g", opt->beta2);
        snprintf(vals[4], sizeof vals[4], "%.9g", opt->eps);
        snprintf(vals[5], sizeof vals[5], "%.9g", opt->weight_decay);
        snprintf(vals[6], sizeof vals[6], "%.9g", opt->momentum);
        snprintf(vals[7], sizeof vals[7], "%s", opt->decoupled ? "decoupled" : opt->nesterov ? "nesterov" : "none");
        kv[2 * nm] = "optim.kind"; kv[2 * nm + 1] = sf__optim_kind_name(opt->kind); nm++;
        for (i = 0; i < 8; i++) { kv[2 * nm] = keys[i]; kv[2 * nm + 1] = vals[i]; nm++; }
    }
    r = sf_safetensors_write_to_func(ctx, fn, user, items, n_items, kv, nm);
    SF_FREE(items);
    SF_FREE((void *)kv);
    return r;
}

/* Checks that every tensor of ps is in st with its shape; copies them only if all are. */
static sf_result sf__load_params(sf_context *ctx, const sf_safetensors *st, sf_params *ps, const char *what)
{
    int i, pass, d;
    for (pass = 0; pass < 2; pass++)
        for (i = 0; i < ps->count; i++) {
            sf_tensor *p = ps->tensors[i];
            const sf_st_tensor *e = sf_safetensors_find(st, ps->names[i]);
            int same = e && e->ndim == p->ndim;
            for (d = 0; same && d < p->ndim; d++) same = e->shape[d] == p->shape[d];
            if (pass == 0) {
                char s[64];
                if (!e) return sf_error(ctx, SF_ERR_FORMAT, "checkpoint: %s tensor '%s' is missing", what, ps->names[i]);
                if (!same) return sf_error(ctx, SF_ERR_SHAPE, "checkpoint: %s tensor '%s' has another shape than %s",
                                           what, ps->names[i], sf_tensor_shape_str(p, s, sizeof s));
                if (e->dtype != SF_DTYPE_F32 && e->dtype != SF_DTYPE_F64 && e->dtype != SF_DTYPE_F16 && e->dtype != SF_DTYPE_BF16)
                    return sf_error(ctx, SF_ERR_UNSUPPORTED, "checkpoint: %s tensor '%s' has dtype %s, not a float type",
                                    what, ps->names[i], sf_dtype_name(e->dtype));
            } else {
                sf_safetensors_read_f32(ctx, e, p->data, p->size);
            }
        }
    return SF_OK;
}

SFDEF sf_result sf_checkpoint_load_memory(sf_context *ctx, const void *buf, size_t size, sf_params *ps, sf_optimizer *opt)
{
    sf_safetensors st;
    sf_result r = sf_safetensors_parse(ctx, buf, size, &st);
    if (r != SF_OK) return r;
    if (opt) {
        const char *kind = sf_safetensors_meta(&st, "optim.kind"), *step = sf_safetensors_meta(&st, "optim.step");
        char *end = NULL;
        long long s = step ? strtoll(step, &end, 10) : -1;
        if (!kind || strcmp(kind, sf__optim_kind_name(opt->kind)) != 0)
            r = sf_error(ctx, SF_ERR_FORMAT, "checkpoint: no %s optimizer state (optim.kind is %s)",
                         sf__optim_kind_name(opt->kind), kind ? kind : "missing");
        else if (!step || !end || *end || s < 0)
            r = sf_error(ctx, SF_ERR_FORMAT, "checkpoint: bad optim.step '%s'", step ? step : "(missing)");
        /* validate everything before changing anything */
        if (r == SF_OK) {
            r = sf__load_params(ctx, &st, ps, "parameter");
            if (r == SF_OK) r = sf__load_params(ctx, &st, &opt->state, "optimizer");
            if (r == SF_OK) opt->step = s;
        }
    } else {
        r = sf__load_params(ctx, &st, ps, "parameter");
    }
    sf_safetensors_free(&st);
    return r;
}

/* --- files ------------------------------------------------------------------------------------ */
#ifndef SF_NO_STDIO
SFDEF sf_result sf_read_file(sf_context *ctx, const char *path, unsigned char **data, size_t *size)
{
    FILE *f = fopen(path, "rb");
    unsigned char *buf = NULL;
    size_t len = 0, cap = 0;
    *data = NULL;
    *size = 0;
    if (!f) return sf_error(ctx, SF_ERR_IO, "%s: cannot open for reading", path);
    for (;;) {
        size_t got;
        if (len == cap) {
            size_t nc = cap ? cap * 2 : 65536;
            unsigned char *nb;
            if (nc < cap) { fclose(f); SF_FREE(buf); return sf_error(ctx, SF_ERR_NOMEM, "%s: file too large", path); }
            nb = (unsigned char *)SF_REALLOC(buf, nc);
            if (!nb) { fclose(f); SF_FREE(buf); return sf_error(ctx, SF_ERR_NOMEM, "%s: out of memory reading the file", path); }
            buf = nb;
            cap = nc;
        }
        got = fread(buf + len, 1, cap - len, f);
        len += got;
        if (got == 0) break;
    }
    if (ferror(f)) { fclose(f); SF_FREE(buf); return sf_error(ctx, SF_ERR_IO, "%s: read error", path); }
    fclose(f);
    *data = buf;
    *size = len;
    return SF_OK;
}

static int sf__file_write(void *user, const void *data, size_t size)
{
    return fwrite(data, 1, size, (FILE *)user) != size;
}

SFDEF sf_result sf_write_file_atomic(sf_context *ctx, const char *path, sf_produce_fn produce, void *user)
{
    char tmp[4096];
    FILE *f = NULL;
    int attempt;
    sf_result r;
    size_t plen = strlen(path);
    if (plen + 32 > sizeof tmp) return sf_error(ctx, SF_ERR_INVALID, "%s: path too long", path);
    /* a fresh temp name next to the target (same file system, so rename is atomic); "x" never
       opens an existing file, so no file of the user's is clobbered */
    for (attempt = 0; attempt < 100 && !f; attempt++) {
        snprintf(tmp, sizeof tmp, "%s.sf-partial-%d", path, attempt);
        f = fopen(tmp, "wbx");
    }
    if (!f) return sf_error(ctx, SF_ERR_IO, "%s: cannot create a temporary file next to it", path);
    r = produce(ctx, sf__file_write, f, user);
    if (fflush(f) != 0 || ferror(f)) {
        if (r == SF_OK) r = sf_error(ctx, SF_ERR_IO, "%s: write failed (disk full?)", path);
    }
    if (fclose(f) != 0 && r == SF_OK) r = sf_error(ctx, SF_ERR_IO, "%s: write failed on close", path);
    if (r != SF_OK) { remove(tmp); return r; }
#ifdef _WIN32
    remove(path); /* Windows rename does not replace */
#endif
    if (rename(tmp, path) != 0) {
        remove(tmp);
        return sf_error(ctx, SF_ERR_IO, "%s: cannot rename the temporary file into place", path);
    }
    return SF_OK;
}

typedef struct sf__st_write_args { const sf_st_write_item *items; int n_items; const char *const *meta; int n_meta; } sf__st_write_args;
static sf_result sf__produce_st(sf_context *ctx, sf_write_fn fn, void *fn_user, void *user)
{
    sf__st_write_args *a = (sf__st_write_args *)user;
    return sf_safetensors_write_to_func(ctx, fn, fn_user, a->items, a->n_items, a->meta, a->n_meta);
}

SFDEF sf_result sf_safetensors_write_file(sf_context *ctx, const char *path, const sf_st_write_item *items,
                                          int n_items, const char *const *meta, int n_meta)
{
    sf__st_write_args a;
    a.items = items; a.n_items = n_items; a.meta = meta; a.n_meta = n_meta;
    return sf_write_file_atomic(ctx, path, sf__produce_st, &a);
}

SFDEF sf_result sf_safetensors_load_file(sf_context *ctx, const char *path, sf_safetensors *out)
{
    unsigned char *buf;
    size_t size;
    sf_result r = sf_read_file(ctx, path, &buf, &size);
    memset(out, 0, sizeof *out);
    if (r != SF_OK) return r;
    r = sf_safetensors_parse(ctx, buf, size, out);
    if (r != SF_OK) {
        char msg[sizeof ctx->message];
        memcpy(msg, ctx->message, sizeof msg);
        SF_FREE(buf);
        return sf_error(ctx, r, "%s: %s", path, msg);
    }
    out->owned = buf;
    return SF_OK;
}

typedef struct sf__ckpt_args { const sf_params *ps; const sf_optimizer *opt; const char *const *meta; int n_meta; } sf__ckpt_args;
static sf_result sf__produce_ckpt(sf_context *ctx, sf_write_fn fn, void *fn_user, void *user)
{
    sf__ckpt_args *a = (sf__ckpt_args *)user;
    return sf_checkpoint_save_to_func(ctx, fn, fn_user, a->ps, a->opt, a->meta, a->n_meta);
}

SFDEF sf_result sf_checkpoint_save(sf_context *ctx, const char *path, const sf_params *ps, const sf_optimizer *opt,
                                   const char *const *meta, int n_meta)
{
    sf__ckpt_args a;
    a.ps = ps; a.opt = opt; a.meta = meta; a.n_meta = n_meta;
    return sf_write_file_atomic(ctx, path, sf__produce_ckpt, &a);
}

SFDEF sf_result sf_checkpoint_load(sf_context *ctx, const char *path, sf_params *ps, sf_optimizer *opt)
{
    unsigned char *buf;
    size_t size;
    sf_result r = sf_read_file(ctx, path, &buf, &size);
    if (r != SF_OK) return r;
    r = sf_checkpoint_load_memory(ctx, buf, size, ps, opt);
    SF_FREE(buf);
    if (r != SF_OK) {
        char msg[sizeof ctx->message];
        memcpy(msg, ctx->message, sizeof msg);
        return sf_error(ctx, r, "%s: %s", path, msg);
    }
    return SF_OK;
}
#endif /* SF_NO_STDIO */

/* --- gradient checking ------------------------------------------------------------------------ */
#ifndef SF_NO_TRAINING
static double sf__gc_eval(sf_tape *t, sf_gradcheck_fn fn, void *user, sf_tensor **inputs, const float *r, size_t n, int *ok)
{
    sf_tensor *y;
    double s = 0;
    size_t i;
    sf_tape_reset(t);
    t->no_grad = 1;
    y = fn(t, inputs, user);
    t->no_grad = 0;
    if (!y || y->size != n) { *ok = 0; return 0; }
    for (i = 0; i < n; i++) s += (double)r[i] * y->data[i];
    return s;
}

SFDEF sf_result sf_gradcheck(sf_context *ctx, sf_gradcheck_fn fn, void *user, sf_tensor **inputs, int n_inputs,
                             const sf_gradcheck_options *o, sf_gradcheck_report *rep)
{
    sf_gradcheck_options z;
    sf_tape t;
    sf_tensor *y;
    sf_rng rng;
    float *r = NULL, **analytic;
    double h, atol, rtol;
    int i, max_per, ok = 1;
    size_t n, q;
    sf_result res = SF_OK;
    memset(&z, 0, sizeof z);
    if (!o) o = &z;
    memset(rep, 0, sizeof *rep);
    h = o->step > 0 ? o->step : 1e-3;
    atol = o->atol > 0 ? o->atol : 1e-3;
    rtol = o->rtol > 0 ? o->rtol : 1e-2;
    max_per = o->max_per_input > 0 ? o->max_per_input : 64;
    sf_rng_seed(&rng, o->seed, 7);
    analytic = (float **)sf__calloc(ctx, (size_t)n_inputs + 1, sizeof(float *));
    if (!analytic) return SF_ERR_NOMEM;
    sf_tape_init(&t, ctx);
    y = fn(&t, inputs, user);
    if (!y) { res = ctx->result ? ctx->result : SF_ERR_INVALID; goto done; }
    n = y->size;
    r = (float *)sf__alloc(ctx, n ? n : 1, sizeof(float));
    if (!r) { res = SF_ERR_NOMEM; goto done; }
    for (q = 0; q < n; q++) r[q] = 2.0f * sf_rng_uniform(&rng) - 1.0f;
    for (i = 0; i < n_inputs; i++) sf_tensor_zero_grad(inputs[i]);
    if ((res = sf_backward_from(&t, y, r)) != SF_OK) goto done;
    for (i = 0; i < n_inputs; i++) {
        analytic[i] = (float *)sf__alloc(ctx, inputs[i]->size ? inputs[i]->size : 1, sizeof(float));
        if (!analytic[i]) { res = SF_ERR_NOMEM; goto done; }
        if (inputs[i]->grad) memcpy(analytic[i], inputs[i]->grad, inputs[i]->size * sizeof(float));
        else memset(analytic[i], 0, inputs[i]->size * sizeof(float));
    }
    for (i = 0; i < n_inputs && ok; i++) {
        sf_tensor *x = inputs[i];
        size_t count = x->size <= (size_t)max_per ? x->size : (size_t)max_per, c;
        for (c = 0; c < count && ok; c++) {
            size_t idx = x->size <= (size_t)max_per ? c : sf_rng_below(&rng, (uint32_t)(x->size > 0xffffffffu ? 0xffffffffu : x->size));
            float orig = x->data[idx], xp = (float)(orig + h), xm = (float)(orig - h);
            double lp, lm, num, ana = analytic[i][idx], err;
            x->data[idx] = xp;
            lp = sf__gc_eval(&t, fn, user, inputs, r, n, &ok);
            x->data[idx] = xm;
            lm = sf__gc_eval(&t, fn, user, inputs, r, n, &ok);
            x->data[idx] = orig;
            /* the float perturbation actually applied, not the nominal 2h */
            num = (lp - lm) / ((double)xp - (double)xm);
            err = fabs(num - ana);
            rep->checked++;
            if (err > atol + rtol * (fabs(num) > fabs(ana) ? fabs(num) : fabs(ana))) rep->failed++;
            if (err > rep->max_abs_err || rep->checked == 1) {
                rep->max_abs_err = err;
                rep->worst_input = i;
                rep->worst_index = idx;
                rep->worst_analytic = ana;
                rep->worst_numeric = num;
            }
        }
    }
    if (!ok) res = sf_error(ctx, SF_ERR_INVALID, "sf_gradcheck: the function failed on a perturbed input");
done:
    for (i = 0; i < n_inputs; i++) SF_FREE(analytic[i]);
    SF_FREE((void *)analytic);
    SF_FREE(r);
    sf_tape_release(&t);
    return res;
}
#endif /* SF_NO_TRAINING */

/* ============================================================================================== */
/* === mesh: types, I/O, normals, adjacency, sampling =========================================== */
/* ============================================================================================== */

SFDEF void sf_mesh_free(sf_mesh *m)
{
    SF_FREE(m->positions);
    SF_FREE(m->faces);
    SF_FREE(m->normals);
    SF_FREE(m->colors);
    memset(m, 0, sizeof *m);
}

SFDEF sf_result sf_mesh_copy(sf_context *ctx, const sf_mesh *src, sf_mesh *dst)
{
    sf_result r = sf_mesh_alloc(ctx, dst, src->n_vertices, src->n_faces, src->normals != NULL, src->colors != NULL);
    if (r != SF_OK) return r;
    memcpy(dst->positions, src->positions, sizeof(float) * 3 * (size_t)src->n_vertices);
    if (src->n_faces) memcpy(dst->faces, src->faces, sizeof(int32_t) * 3 * (size_t)src->n_faces);
    if (src->normals) memcpy(dst->normals, src->normals, sizeof(float) * 3 * (size_t)src->n_vertices);
    if (src->colors) memcpy(dst->colors, src->colors, 4 * (size_t)src->n_vertices);
    return SF_OK;
}

SFDEF sf_result sf_mesh_alloc(sf_context *ctx, sf_mesh *m, int nv, int nf, int with_normals, int with_colors)
{
    memset(m, 0, sizeof *m);
    if (nv < 0 || nf < 0 || nv > SF_MESH_MAX_ELEMENTS || nf > SF_MESH_MAX_ELEMENTS)
        return sf_error(ctx, SF_ERR_RANGE, "sf_mesh_alloc: %d vertices, %d faces is out of range", nv, nf);
    m->positions = (float *)sf__calloc(ctx, (size_t)nv * 3 + 1, sizeof(float));
    m->faces = (int32_t *)sf__calloc(ctx, (size_t)nf * 3 + 1, sizeof(int32_t));
    if (with_normals) m->normals = (float *)sf__calloc(ctx, (size_t)nv * 3 + 1, sizeof(float));
    if (with_colors) m->colors = (unsigned char *)sf__calloc(ctx, (size_t)nv * 4 + 1, 1);
    if (!m->positions || !m->faces || (with_normals && !m->normals) || (with_colors && !m->colors)) {
        sf_mesh_free(m);
        return SF_ERR_NOMEM;
    }
    m->n_vertices = nv;
    m->n_faces = nf;
    return SF_OK;
}

/* --- number parsing: locale-independent (an engine may run under any locale) ----------------- */
static int sf__is_digit(char c) { return c >= '0' && c <= '9'; }

/* Parses a decimal number at s; returns 0 if there is none. Up to 19 significant digits are
   exact; one multiplication by an exact power of ten rounds once for typical inputs. */
static int sf__parse_double(const char *s, const char **end, double *out)
{
    static const double p10[23] = {1e0, 1e1, 1e2, 1e3, 1e4, 1e5, 1e6, 1e7, 1e8, 1e9, 1e10, 1e11,
                                   1e12, 1e13, 1e14, 1e15, 1e16, 1e17, 1e18, 1e19, 1e20, 1e21, 1e22};
    const char *p = s;
    uint64_t m = 0;
    int neg = 0, digits = 0, any = 0;
    long e10 = 0;
    double v;
    if (*p == '+' || *p == '-') neg = *p++ == '-';
    for (; sf__is_digit(*p); p++) {
        any = 1;
        if (digits < 19) { m = m * 10 + (uint64_t)(*p - '0'); if (m) digits++; }
        else e10++;
    }
    if (*p == '.') {
        for (p++; sf__is_digit(*p); p++) {
            any = 1;
            if (digits < 19) { m = m * 10 + (uint64_t)(*p - '0'); if (m) digits++; e10--; }
        }
    }
    if (!any) return 0;
    if (*p == 'e' || *p == 'E') {
        const char *q = p + 1;
        int eneg = 0;
        long e = 0;
        if (*q == '+' || *q == '-') eneg = *q++ == '-';
        if (sf__is_digit(*q)) {
            for (; sf__is_digit(*q); q++) if (e < 100000) e = e * 10 + (*q - '0');
            e10 += eneg ? -e : e;
            p = q;
        }
    }
    v = (double)m;
    if (m == 0 || e10 < -400) v = 0.0;
    else if (e10 > 400) v = HUGE_VAL;
    else {
        while (e10 > 22) { v *= 1e22; e10 -= 22; }
        while (e10 < -22) { v /= 1e22; e10 += 22; }
        v = e10 >= 0 ? v * p10[e10] : v / p10[-e10];
    }
    *out = neg ? -v : v;
    *end = p;
    return 1;
}

static int sf__parse_long(const char *s, const char **end, long long *out)
{
    const char *p = s;
    long long v = 0;
    int neg = 0;
    if (*p == '+' || *p == '-') neg = *p++ == '-';
    if (!sf__is_digit(*p)) return 0;
    for (; sf__is_digit(*p); p++) {
        if (v > 100000000000LL) return 0; /* far beyond any index or count we accept */
        v = v * 10 + (*p - '0');
    }
    *out = neg ? -v : v;
    *end = p;
    return 1;
}

/* Shortest of %.6g .. %.9g that reads back as the same float; '.' whatever the locale. */
static int sf__format_float(char *buf, size_t cap, float f)
{
    int prec, n = 0;
    for (prec = 6; prec <= 9; prec++) {
        double back;
        const char *end;
        char *c;
        n = snprintf(buf, cap, "%.*g", prec, (double)f);
        for (c = buf; *c; c++) if (*c == ',') *c = '.';
        if (sf__parse_double(buf, &end, &back) && (float)back == f) break;
    }
    return n;
}

/* --- growable arrays and a buffered writer ---------------------------------------------------- */
typedef struct sf__vec { void *p; size_t n, cap, elem; } sf__vec;

static void *sf__vec_push(sf__vec *v, size_t count)
{
    if (v->n + count > v->cap) {
        size_t cap = v->cap ? v->cap : 256, bytes;
        void *np;
        while (cap < v->n + count) cap *= 2;
        if (cap > (size_t)SF_MESH_MAX_ELEMENTS * 4 || !sf__mul_size(cap, v->elem, &bytes)) return NULL;
        np = SF_REALLOC(v->p, bytes);
        if (!np) return NULL;
        v->p = np;
        v->cap = cap;
    }
    v->n += count;
    return (char *)v->p + (v->n - count) * v->elem;
}

typedef struct sf__out { sf_write_fn fn; void *user; char buf[8192]; size_t len; int failed; } sf__out;

static void sf__out_flush(sf__out *o)
{
    if (o->len && !o->failed && o->fn(o->user, o->buf, o->len)) o->failed = 1;
    o->len = 0;
}
static void sf__out_bytes(sf__out *o, const void *data, size_t n)
{
    const char *d = (const char *)data;
    while (n) {
        size_t k = sizeof o->buf - o->len < n ? sizeof o->buf - o->len : n;
        memcpy(o->buf + o->len, d, k);
        o->len += k; d += k; n -= k;
        if (o->len == sizeof o->buf) sf__out_flush(o);
    }
}
static void sf__out_str(sf__out *o, const char *s) { sf__out_bytes(o, s, strlen(s)); }
static void sf__out_float(sf__out *o, float f)
{
    char b[32];
    sf__format_float(b, sizeof b, f);
    sf__out_str(o, b);
}
static void sf__out_int(sf__out *o, long long v)
{
    char b[32];
    snprintf(b, sizeof b, "%lld", v);
    sf__out_str(o, b);
}

/* --- text scanning ---------------------------------------------------------------------------- */
typedef struct sf__scan {
    const char *p;            /* NUL-terminated copy of the input */
    const char *base;         /* its first byte (offsets into the original bytes) */
    int line;
    const char *name;
    sf_context *ctx;
    int hash_comments;        /* '#' starts a comment (OBJ, OFF) */
} sf__scan;

static sf_result sf__scan_fail(sf__scan *s, const char *fmt, ...)
#if defined(__GNUC__) || defined(__clang__)
    __attribute__((format(printf, 2, 3)))
#endif
    ;
static sf_result sf__scan_fail(sf__scan *s, const char *fmt, ...)
{
    char msg[200];
    va_list ap;
    va_start(ap, fmt);
    vsnprintf(msg, sizeof msg, fmt, ap);
    va_end(ap);
    return sf_error(s->ctx, SF_ERR_FORMAT, "%s:%d: %s", s->name, s->line, msg);
}

/* Skips blanks (and a comment) on the current line. */
static void sf__scan_blank(sf__scan *s)
{
    while (*s->p == ' ' || *s->p == '\t' || *s->p == '\r' || *s->p == '\v' || *s->p == '\f') s->p++;
    if (s->hash_comments && *s->p == '#')
        while (*s->p && *s->p != '\n') s->p++;
}
static int sf__scan_eol(sf__scan *s) { sf__scan_blank(s); return *s->p == '\n' || *s->p == 0; }
static void sf__scan_next_line(sf__scan *s)
{
    while (*s->p && *s->p != '\n') s->p++;
    if (*s->p == '\n') { s->p++; s->line++; }
}
/* Skips whitespace, newlines and comments. */
static void sf__scan_space(sf__scan *s)
{
    for (;;) {
        sf__scan_blank(s);
        if (*s->p != '\n') return;
        s->p++;
        s->line++;
    }
}
static int sf__scan_double(sf__scan *s, double *v, int cross_lines)
{
    const char *end;
    if (cross_lines) sf__scan_space(s); else sf__scan_blank(s);
    if (!sf__parse_double(s->p, &end, v)) return 0;
    if (*end && *end != ' ' && *end != '\t' && *end != '\r' && *end != '\n' && !(s->hash_comments && *end == '#')) return 0;
    s->p = end;
    return 1;
}
static int sf__scan_long(sf__scan *s, long long *v, int cross_lines)
{
    const char *end;
    if (cross_lines) sf__scan_space(s); else sf__scan_blank(s);
    if (!sf__parse_long(s->p, &end, v)) return 0;
    if (*end && *end != ' ' && *end != '\t' && *end != '\r' && *end != '\n' && !(s->hash_comments && *end == '#')) return 0;
    s->p = end;
    return 1;
}

/* --- the mesh under construction -------------------------------------------------------------- */
typedef struct sf__mb {
    sf__vec pos, faces, normals, colors, poly;
    int n_vertices;            /* vertices known up front (OFF, PLY) or counted (OBJ) */
    int want_normals, want_colors;
    int drop_invalid;
    sf_mesh_load_report rep;
} sf__mb;

static void sf__mb_init(sf__mb *b)
{
    memset(b, 0, sizeof *b);
    b->pos.elem = sizeof(float);
    b->faces.elem = sizeof(int32_t);
    b->normals.elem = sizeof(float);
    b->colors.elem = 1;
    b->poly.elem = sizeof(int32_t);
}
static void sf__mb_free(sf__mb *b)
{
    SF_FREE(b->pos.p); SF_FREE(b->faces.p); SF_FREE(b->normals.p); SF_FREE(b->colors.p); SF_FREE(b->poly.p);
}

static sf_result sf__mb_vertex(sf__scan *s, sf__mb *b, const double *xyz)
{
    float *p;
    int i;
    for (i = 0; i < 3; i++)
        if (!(fabs(xyz[i]) <= FLT_MAX))
            return sf__scan_fail(s, "vertex %lu has a NaN, infinite or out-of-float-range coordinate",
                                 (unsigned long)(b->pos.n / 3));
    p = (float *)sf__vec_push(&b->pos, 3);
    if (!p) return sf_error(s->ctx, SF_ERR_NOMEM, "%s: out of memory for vertices", s->name);
    for (i = 0; i < 3; i++) p[i] = (float)xyz[i];
    return SF_OK;
}

/* double to float without the undefined behaviour of an out-of-range conversion */
static float sf__to_float(double v)
{
    if (v > FLT_MAX) return FLT_MAX;
    if (v < -FLT_MAX) return -FLT_MAX;
    return v == v ? (float)v : 0.0f;
}

static unsigned char sf__color_byte(double v, int is_float)
{
    if (is_float) v *= 255.0;
    if (!(v > 0)) return 0;
    if (v >= 255) return 255;
    return (unsigned char)(v + 0.5);
}

/* Sets vertex i's color (RGBA; the colors array is created on first use, white before). */
static sf_result sf__mb_color(sf__scan *s, sf__mb *b, size_t i, const double *rgba, int n, int is_float)
{
    unsigned char *c;
    int k;
    while (b->colors.n < (i + 1) * 4) {
        unsigned char *w = (unsigned char *)sf__vec_push(&b->colors, 4);
        if (!w) return sf_error(s->ctx, SF_ERR_NOMEM, "%s: out of memory for colors", s->name);
        w[0] = w[1] = w[2] = w[3] = 255;
    }
    c = (unsigned char *)b->colors.p + i * 4;
    for (k = 0; k < n && k < 4; k++) c[k] = sf__color_byte(rgba[k], is_float);
    return SF_OK;
}

/* Adds the polygon in b->poly as a triangle fan after checking its indices. */
static sf_result sf__mb_polygon(sf__scan *s, sf__mb *b)
{
    const int32_t *ix = (const int32_t *)b->poly.p;
    int n = (int)b->poly.n, i;
    int32_t *t;
    for (i = 0; i < n; i++)
        if (ix[i] < 0 || ix[i] >= b->n_vertices) {
            if (b->drop_invalid) { b->rep.faces_dropped++; return SF_OK; }
            return sf__scan_fail(s, "face %lu uses vertex %d, outside [0, %d)", (unsigned long)(b->faces.n / 3), ix[i], b->n_vertices);
        }
    if (n < 3) {
        if (b->drop_invalid) { b->rep.faces_dropped++; return SF_OK; }
        return sf__scan_fail(s, "face %lu has %d corners, a face needs at least 3", (unsigned long)(b->faces.n / 3), n);
    }
    if (n > 3) b->rep.polygons_triangulated++;
    t = (int32_t *)sf__vec_push(&b->faces, (size_t)(n - 2) * 3);
    if (!t) return sf_error(s->ctx, SF_ERR_NOMEM, "%s: out of memory for faces", s->name);
    for (i = 1; i + 1 < n; i++) { t[0] = ix[0]; t[1] = ix[i]; t[2] = ix[i + 1]; t += 3; }
    return SF_OK;
}

static sf_result sf__mb_poly_add(sf__scan *s, sf__mb *b, long long index)
{
    int32_t *p;
    if (index < INT32_MIN || index > INT32_MAX) index = -1;
    p = (int32_t *)sf__vec_push(&b->poly, 1);
    if (!p) return sf_error(s->ctx, SF_ERR_NOMEM, "%s: out of memory for a polygon", s->name);
    *p = (int32_t)index;
    return SF_OK;
}

/* Moves the built arrays into a mesh. */
static sf_result sf__mb_finish(sf_context *ctx, sf__mb *b, sf_mesh *out)
{
    size_t nv = b->pos.n / 3;
    memset(out, 0, sizeof *out);
    if (b->colors.p && b->colors.n < nv * 4) {
        /* pad: vertices after the last colored one are white */
        unsigned char *w = (unsigned char *)sf__vec_push(&b->colors, nv * 4 - b->colors.n);
        if (!w) return sf_error(ctx, SF_ERR_NOMEM, "out of memory for colors");
        memset(w, 255, (size_t)((unsigned char *)b->colors.p + b->colors.n - w));
    }
    if (!b->pos.p) b->pos.p = SF_MALLOC(sizeof(float));
    if (!b->faces.p) b->faces.p = SF_MALLOC(sizeof(int32_t));
    if (!b->pos.p || !b->faces.p) return sf_error(ctx, SF_ERR_NOMEM, "out of memory");
    out->n_vertices = (int)nv;
    out->n_faces = (int)(b->faces.n / 3);
    out->positions = (float *)b->pos.p;
    out->faces = (int32_t *)b->faces.p;
    out->normals = b->normals.n == nv * 3 && nv ? (float *)b->normals.p : NULL;
    out->colors = (unsigned char *)b->colors.p;
    if (!out->normals) SF_FREE(b->normals.p);
    SF_FREE(b->poly.p);
    memset(b, 0, sizeof *b);
    return SF_OK;
}

/* --- OBJ -------------------------------------------------------------------------------------- */
static sf_result sf__load_obj(sf__scan *s, sf__mb *b)
{
    const char *start = s->p;
    int nv = 0, line0 = s->line;
    sf_result r;
    /* pass 1: count vertices so positive indices can be checked as they are read */
    while (*s->p) {
        sf__scan_blank(s);
        if (s->p[0] == 'v' && (s->p[1] == ' ' || s->p[1] == '\t')) {
            if (nv == SF_MESH_MAX_ELEMENTS) return sf__scan_fail(s, "more than %d vertices", SF_MESH_MAX_ELEMENTS);
            nv++;
        }
        sf__scan_next_line(s);
    }
    b->n_vertices = nv;
    s->p = start;
    s->line = line0;
    nv = 0;
    while (*s->p) {
        sf__scan_blank(s);
        if (s->p[0] == 'v' && (s->p[1] == ' ' || s->p[1] == '\t')) {
            double v[7];
            int n = 0;
            s->p++;
            while (n < 7 && sf__scan_double(s, &v[n], 0)) n++;
            if (n < 3) return sf__scan_fail(s, "a vertex needs 3 coordinates, found %d", n);
            if (!sf__scan_eol(s)) return sf__scan_fail(s, "unexpected text after the vertex coordinates");
            if ((r = sf__mb_vertex(s, b, v)) != SF_OK) return r;
            if (n >= 6 && (r = sf__mb_color(s, b, (size_t)nv, v + 3, 3, 1)) != SF_OK) return r;
            nv++;
        } else if (s->p[0] == 'f' && (s->p[1] == ' ' || s->p[1] == '\t')) {
            s->p++;
            b->poly.n = 0;
            while (!sf__scan_eol(s)) {
                long long ix;
                const char *end;
                if (!sf__parse_long(s->p, &end, &ix)) return sf__scan_fail(s, "bad face corner (expected an index)");
                if (ix == 0) return sf__scan_fail(s, "face index 0 (OBJ indices start at 1)");
                ix = ix > 0 ? ix - 1 : nv + ix;      /* negative: relative to the vertices so far */
                s->p = end;
                while (*s->p && *s->p != ' ' && *s->p != '\t' && *s->p != '\r' && *s->p != '\n') {
                    if (*s->p != '/' && *s->p != '-' && !sf__is_digit(*s->p)) return sf__scan_fail(s, "bad face corner");
                    s->p++;                        /* the /vt/vn part */
                }
                if ((r = sf__mb_poly_add(s, b, ix)) != SF_OK) return r;
            }
            if ((r = sf__mb_polygon(s, b)) != SF_OK) return r;
        }
        sf__scan_next_line(s);
    }
    return SF_OK;
}

/* --- OFF -------------------------------------------------------------------------------------- */
static sf_result sf__load_off(sf__scan *s, sf__mb *b, size_t size)
{
    char word[16];
    int n = 0, has_c = 0, has_n = 0, has_st = 0, i;
    long long nv, nf, ne;
    const char *w;
    sf_result r;
    sf__scan_space(s);
    while (n < 15 && ((*s->p >= 'A' && *s->p <= 'Z') || (*s->p >= 'a' && *s->p <= 'z') || sf__is_digit(*s->p))) word[n++] = *s->p++;
    word[n] = 0;
    if (n < 3 || strcmp(word + n - 3, "OFF") != 0) return sf__scan_fail(s, "not an OFF file (header '%s')", word);
    for (w = word; w < word + n - 3; w++) {
        if (w[0] == 'S' && w[1] == 'T') { has_st = 1; w++; }
        else if (*w == 'C') has_c = 1;
        else if (*w == 'N') has_n = 1;
        else return sf_error(s->ctx, SF_ERR_UNSUPPORTED, "%s:%d: OFF variant '%s' is not supported", s->name, s->line, word);
    }
    (void)has_c; /* colors are read wherever a vertex line has them */
    if (!sf__scan_long(s, &nv, 1) || !sf__scan_long(s, &nf, 1) || !sf__scan_long(s, &ne, 1))
        return sf__scan_fail(s, "expected the counts 'vertices faces edges'");
    /* a vertex takes at least 6 bytes ("0 0 0\n"), a face at least 8 ("3 0 1 2\n") */
    if (nv < 0 || nf < 0 || ne < 0 || nv > SF_MESH_MAX_ELEMENTS || nf > SF_MESH_MAX_ELEMENTS ||
        (unsigned long long)nv > size / 6 || (unsigned long long)nf > size / 8)
        return sf__scan_fail(s, "counts %lld vertices, %lld faces do not fit a %lu-byte file", nv, nf, (unsigned long)size);
    b->n_vertices = (int)nv;
    sf__scan_next_line(s);
    for (i = 0; i < nv; i++) {
        double v[3], extra[8];
        int k, ne2 = 0, is_float = 0, skip = has_n * 3 + has_st * 2;
        for (k = 0; k < 3; k++)
            if (!sf__scan_double(s, &v[k], 1)) return sf__scan_fail(s, "vertex %d: expected 3 coordinates", i);
        if ((r = sf__mb_vertex(s, b, v)) != SF_OK) return r;
        if (has_n) {
            float *nn = (float *)sf__vec_push(&b->normals, 3);
            if (!nn) return sf_error(s->ctx, SF_ERR_NOMEM, "%s: out of memory", s->name);
            for (k = 0; k < 3; k++) {
                if (!sf__scan_double(s, &extra[0], 0)) return sf__scan_fail(s, "vertex %d: expected a normal", i);
                nn[k] = sf__to_float(extra[0]);
            }
            skip -= 3;
        }
        /* the rest of the line: colors (3 or 4 numbers, 0..255 or 0..1), texture coordinates */
        while (ne2 < 8 && !sf__scan_eol(s)) {
            const char *t0 = s->p;
            if (!sf__scan_double(s, &extra[ne2], 0)) return sf__scan_fail(s, "vertex %d: unexpected text", i);
            for (; t0 < s->p; t0++) if (*t0 == '.' || *t0 == 'e' || *t0 == 'E') is_float = 1;
            ne2++;
        }
        if (ne2 - skip >= 3 && (r = sf__mb_color(s, b, (size_t)i, extra, ne2 - skip, is_float)) != SF_OK) return r;
        sf__scan_next_line(s);
    }
    for (i = 0; i < nf; i++) {
        long long c, ix;
        int k;
        if (!sf__scan_long(s, &c, 1)) return sf__scan_fail(s, "face %d: expected its corner count", i);
        if (c < 0 || c > 1000000) return sf__scan_fail(s, "face %d: corner count %lld", i, c);
        b->poly.n = 0;
        for (k = 0; k < c; k++) {
            if (!sf__scan_long(s, &ix, 0)) return sf__scan_fail(s, "face %d: expected %lld indices", i, c);
            if ((r = sf__mb_poly_add(s, b, ix)) != SF_OK) return r;
        }
        if ((r = sf__mb_polygon(s, b)) != SF_OK) return r;
        sf__scan_next_line(s);             /* a face color may follow */
    }
    return SF_OK;
}

/* --- PLY -------------------------------------------------------------------------------------- */
enum { SF__PLY_NONE = 0, SF__PLY_I8, SF__PLY_U8, SF__PLY_I16, SF__PLY_U16, SF__PLY_I32, SF__PLY_U32, SF__PLY_F32, SF__PLY_F64 };
#define SF__PLY_MAX_ELEMENTS 16
#define SF__PLY_MAX_PROPS 64

typedef struct sf__ply_prop { int type, count_type; char name[32]; } sf__ply_prop;
typedef struct sf__ply_elem { char name[32]; long long count; int n_props; sf__ply_prop props[SF__PLY_MAX_PROPS]; } sf__ply_elem;

static int sf__ply_type(const char *s)
{
    static const char names[][8] = {"", "char", "uchar", "short", "ushort", "int", "uint", "float", "double"};
    static const char names2[][8] = {"", "int8", "uint8", "int16", "uint16", "int32", "uint32", "float32", "float64"};
    int i;
    for (i = 1; i <= SF__PLY_F64; i++)
        if (strcmp(s, names[i]) == 0 || strcmp(s, names2[i]) == 0) return i;
    return SF__PLY_NONE;
}
static int sf__ply_size(int t) { return t == SF__PLY_I8 || t == SF__PLY_U8 ? 1 : t == SF__PLY_I16 || t == SF__PLY_U16 ? 2 : t == SF__PLY_F64 ? 8 : 4; }

/* Reads one header word into w (at most cap-1 chars); 0 at the end of the line. */
static int sf__ply_word(sf__scan *s, char *w, size_t cap)
{
    size_t n = 0;
    sf__scan_blank(s);
    while (*s->p && *s->p != ' ' && *s->p != '\t' && *s->p != '\r' && *s->p != '\n') {
        if (n + 1 < cap) w[n++] = *s->p;
        s->p++;
    }
    w[n] = 0;
    return n > 0;
}

typedef struct sf__ply_reader {
    int format;                /* 0 ascii, 1 binary little endian, 2 binary big endian */
    const unsigned char *p, *end;
    sf__scan *s;               /* ascii */
    size_t base;               /* byte offset of the data, for messages */
    const unsigned char *data;
} sf__ply_reader;

static int sf__ply_read(sf__ply_reader *r, int type, double *v)
{
    if (r->format == 0) return sf__scan_double(r->s, v, 1);
    {
        int n = sf__ply_size(type), i;
        uint64_t u = 0;
        if (r->end - r->p < n) return 0;
        for (i = 0; i < n; i++) u |= (uint64_t)r->p[r->format == 1 ? i : n - 1 - i] << (8 * i);
        r->p += n;
        switch (type) {
        case SF__PLY_I8: *v = (double)(int8_t)(uint8_t)u; break;
        case SF__PLY_U8: *v = (double)(uint8_t)u; break;
        case SF__PLY_I16: *v = (double)(int16_t)(uint16_t)u; break;
        case SF__PLY_U16: *v = (double)(uint16_t)u; break;
        case SF__PLY_I32: *v = (double)(int32_t)(uint32_t)u; break;
        case SF__PLY_U32: *v = (double)(uint32_t)u; break;
        case SF__PLY_F32: *v = (double)sf__bits_to_float((uint32_t)u); break;
        default: { double d; memcpy(&d, &u, 8); *v = d; break; }
        }
        return 1;
    }
}

static sf_result sf__ply_fail(sf__ply_reader *r, const char *what, const char *elem, long long i)
{
    if (r->format == 0) return sf__scan_fail(r->s, "%s in %s %lld", what, elem, i);
    return sf_error(r->s->ctx, SF_ERR_FORMAT, "%s: byte %lu: %s in %s %lld", r->s->name,
                    (unsigned long)(r->p - r->data), what, elem, i);
}

static sf_result sf__load_ply(sf__scan *s, const unsigned char *data, size_t size, sf__mb *b)
{
    sf__ply_elem el[SF__PLY_MAX_ELEMENTS];
    int n_el = 0, format = -1, e, k;
    char w[64];
    sf__ply_reader rd;
    sf_result r;
    memset(el, 0, sizeof el);
    if (!sf__ply_word(s, w, sizeof w) || strcmp(w, "ply") != 0) return sf__scan_fail(s, "not a PLY file (no 'ply' line)");
    sf__scan_next_line(s);
    for (;;) {
        if (!*s->p) return sf__scan_fail(s, "the header has no end_header");
        if (!sf__ply_word(s, w, sizeof w)) { sf__scan_next_line(s); continue; }
        if (strcmp(w, "end_header") == 0) break;
        if (strcmp(w, "format") == 0) {
            sf__ply_word(s, w, sizeof w);
            if (strcmp(w, "ascii") == 0) format = 0;
            else if (strcmp(w, "binary_little_endian") == 0) format = 1;
            else if (strcmp(w, "binary_big_endian") == 0) format = 2;
            else return sf__scan_fail(s, "unknown PLY format '%s'", w);
        } else if (strcmp(w, "element") == 0) {
            long long c;
            if (n_el == SF__PLY_MAX_ELEMENTS) return sf__scan_fail(s, "more than %d elements", SF__PLY_MAX_ELEMENTS);
            if (!sf__ply_word(s, el[n_el].name, sizeof el[n_el].name) || !sf__scan_long(s, &c, 0) || c < 0 ||
                c > SF_MESH_MAX_ELEMENTS)
                return sf__scan_fail(s, "bad element line (name and a count from 0 to %d)", SF_MESH_MAX_ELEMENTS);
            el[n_el++].count = c;
        } else if (strcmp(w, "property") == 0) {
            sf__ply_elem *cur = n_el ? &el[n_el - 1] : NULL;
            sf__ply_prop *pr;
            if (!cur) return sf__scan_fail(s, "property before any element");
            if (cur->n_props == SF__PLY_MAX_PROPS) return sf__scan_fail(s, "more than %d properties", SF__PLY_MAX_PROPS);
            pr = &cur->props[cur->n_props];
            sf__ply_word(s, w, sizeof w);
            if (strcmp(w, "list") == 0) {
                sf__ply_word(s, w, sizeof w);
                pr->count_type = sf__ply_type(w);
                if (!pr->count_type || pr->count_type == SF__PLY_F32 || pr->count_type == SF__PLY_F64)
                    return sf__scan_fail(s, "list count type '%s' must be an integer type", w);
                sf__ply_word(s, w, sizeof w);
            }
            pr->type = sf__ply_type(w);
            if (!pr->type) return sf__scan_fail(s, "unknown property type '%s'", w);
            if (!sf__ply_word(s, pr->name, sizeof pr->name)) return sf__scan_fail(s, "property without a name");
            cur->n_props++;
        } else if (strcmp(w, "comment") != 0 && strcmp(w, "obj_info") != 0) {
            return sf__scan_fail(s, "unknown header line '%s'", w);
        }
        sf__scan_next_line(s);
    }
    if (format < 0) return sf__scan_fail(s, "the header has no format line");
    sf__scan_next_line(s);
    memset(&rd, 0, sizeof rd);
    rd.format = format;
    rd.s = s;
    rd.data = data;
    rd.p = data + (s->p - s->base);    /* the scanner reads a copy with the same offsets */
    rd.end = data + size;
    for (e = 0; e < n_el; e++)
        if (strcmp(el[e].name, "vertex") == 0) b->n_vertices = (int)el[e].count;
    for (e = 0; e < n_el; e++) {
        sf__ply_elem *E = &el[e];
        int is_vertex = strcmp(E->name, "vertex") == 0, is_face = strcmp(E->name, "face") == 0;
        int role[SF__PLY_MAX_PROPS], has[11], iface = -1, want_n, want_c;
        size_t min_size = 0;
        long long i;
        /* roles: 0-2 x y z, 3-5 nx ny nz, 6-9 r g b a, 10 the face's index list, -1 none */
        static const char role_names[][16] = {"x", "y", "z", "nx", "ny", "nz", "red", "green", "blue", "alpha"};
        memset(has, 0, sizeof has);
        for (k = 0; k < E->n_props; k++) {
            const char *nm = E->props[k].name;
            int q;
            role[k] = -1;
            min_size += (size_t)sf__ply_size(E->props[k].count_type ? E->props[k].count_type : E->props[k].type);
            if (is_vertex && !E->props[k].count_type) {
                for (q = 0; q < 10; q++)
                    if (strcmp(nm, role_names[q]) == 0) role[k] = q;
                if (strcmp(nm, "r") == 0 || strcmp(nm, "diffuse_red") == 0) role[k] = 6;
                if (strcmp(nm, "g") == 0 || strcmp(nm, "diffuse_green") == 0) role[k] = 7;
                if (strcmp(nm, "b") == 0 || strcmp(nm, "diffuse_blue") == 0) role[k] = 8;
                if (strcmp(nm, "a") == 0 || strcmp(nm, "diffuse_alpha") == 0) role[k] = 9;
            }
            if (is_face && E->props[k].count_type && iface < 0 &&
                (strcmp(nm, "vertex_indices") == 0 || strcmp(nm, "vertex_index") == 0)) {
                if (E->props[k].type == SF__PLY_F32 || E->props[k].type == SF__PLY_F64)
                    return sf__scan_fail(s, "face indices must have an integer type");
                iface = k;
                role[k] = 10;
            }
            if (role[k] >= 0) has[role[k]] = 1;
        }
        if (is_vertex && E->count > 0 && !(has[0] && has[1] && has[2]))
            return sf__scan_fail(s, "the vertex element lacks x, y or z");
        if (is_face && E->count > 0 && iface < 0) return sf__scan_fail(s, "the face element has no vertex_indices list");
        /* the counts must fit the bytes that are left */
        if (format && min_size && (unsigned long long)E->count > (unsigned long long)(rd.end - rd.p) / min_size)
            return sf_error(s->ctx, SF_ERR_FORMAT, "%s: %lld %s elements need at least %llu bytes, the file has %lu left",
                            s->name, E->count, E->name, (unsigned long long)E->count * min_size, (unsigned long)(rd.end - rd.p));
        if (!format && (unsigned long long)E->count > (unsigned long long)(size - (size_t)(s->p - s->base)) / 2)
            return sf__scan_fail(s, "%lld %s elements cannot fit the rest of the file", E->count, E->name);
        want_n = is_vertex && has[3] && has[4] && has[5];
        want_c = is_vertex && has[6] && has[7] && has[8];
        for (i = 0; i < E->count; i++) {
            double val[10], v;
            int col_float = 0;
            val[9] = 255;
            for (k = 0; k < E->n_props; k++) {
                const sf__ply_prop *P = &E->props[k];
                if (P->count_type) {
                    double cnt;
                    long long j;
                    if (!sf__ply_read(&rd, P->count_type, &cnt)) return sf__ply_fail(&rd, "truncated data", E->name, i);
                    if (cnt < 0 || cnt > 1000000 ||
                        (format && cnt * sf__ply_size(P->type) > (double)(rd.end - rd.p)))
                        return sf__ply_fail(&rd, "bad list length", E->name, i);
                    if (k == iface) b->poly.n = 0;
                    for (j = 0; j < (long long)cnt; j++) {
                        if (!sf__ply_read(&rd, P->type, &v)) return sf__ply_fail(&rd, "truncated data", E->name, i);
                        /* only an integral value within int range is an index (casting a huge
                           double to an integer would be undefined) */
                        if (k == iface && (r = sf__mb_poly_add(s, b, v == floor(v) && fabs(v) < 2147483648.0 ? (long long)v : -1)) != SF_OK) return r;
                    }
                    if (k == iface && (r = sf__mb_polygon(s, b)) != SF_OK) return r;
                } else {
                    if (!sf__ply_read(&rd, P->type, &v)) return sf__ply_fail(&rd, "truncated or non-numeric data", E->name, i);
                    if (role[k] >= 0 && role[k] < 10) {
                        val[role[k]] = v;
                        if (role[k] >= 6) col_float = P->type == SF__PLY_F32 || P->type == SF__PLY_F64;
                    }
                }
            }
            if (is_vertex) {
                if ((r = sf__mb_vertex(s, b, val)) != SF_OK) return r;
                if (want_n) {
                    float *nn = (float *)sf__vec_push(&b->normals, 3);
                    if (!nn) return sf_error(s->ctx, SF_ERR_NOMEM, "%s: out of memory", s->name);
                    nn[0] = sf__to_float(val[3]); nn[1] = sf__to_float(val[4]); nn[2] = sf__to_float(val[5]);
                }
                if (want_c && (r = sf__mb_color(s, b, (size_t)i, val + 6, 4, col_float)) != SF_OK) return r;
            }
        }
    }
    return SF_OK;
}

/* --- XYZ point sets -------------------------------------------------------------------------- */
static sf_result sf__load_xyz(sf__scan *s, sf__mb *b)
{
    sf_result r;
    while (*s->p) {
        double v[6];
        int n = 0;
        if (!sf__scan_eol(s)) {
            while (n < 6 && sf__scan_double(s, &v[n], 0)) n++;
            if (n < 3) return sf__scan_fail(s, "a point needs 3 coordinates, found %d", n);
            if ((r = sf__mb_vertex(s, b, v)) != SF_OK) return r;
            if (n == 6 || b->normals.n) {
                float *nn = (float *)sf__vec_push(&b->normals, 3);
                if (!nn) return sf_error(s->ctx, SF_ERR_NOMEM, "%s: out of memory", s->name);
                nn[0] = n == 6 ? sf__to_float(v[3]) : 0.0f; nn[1] = n == 6 ? sf__to_float(v[4]) : 0.0f;
                nn[2] = n == 6 ? sf__to_float(v[5]) : 0.0f;
            }
        }
        sf__scan_next_line(s);
    }
    return SF_OK;
}

/* --- loading and saving ----------------------------------------------------------------------- */
static int sf__ends_with_ci(const char *s, const char *suffix)
{
    size_t n = strlen(s), k = strlen(suffix), i;
    if (n < k) return 0;
    for (i = 0; i < k; i++) {
        char a = s[n - k + i], c = suffix[i];
        if (a >= 'A' && a <= 'Z') a = (char)(a - 'A' + 'a');
        if (a != c) return 0;
    }
    return 1;
}

SFDEF sf_mesh_format sf_mesh_format_from_name(const char *name)
{
    if (!name) return SF_MESH_AUTO;
    if (sf__ends_with_ci(name, ".obj")) return SF_MESH_OBJ;
    if (sf__ends_with_ci(name, ".off")) return SF_MESH_OFF;
    if (sf__ends_with_ci(name, ".ply")) return SF_MESH_PLY;
    if (sf__ends_with_ci(name, ".xyz")) return SF_MESH_XYZ;
    return SF_MESH_AUTO;
}

static sf_mesh_format sf__sniff_format(const char *text)
{
    const char *p = text;
    size_t n = 0;
    for (;;) {
        while (*p == ' ' || *p == '\t' || *p == '\r' || *p == '\n') p++;
        if (*p != '#') break;
        while (*p && *p != '\n') p++;
    }
    if (strncmp(p, "ply", 3) == 0 && (p[3] == '\n' || p[3] == '\r')) return SF_MESH_PLY;
    while ((p[n] >= 'A' && p[n] <= 'Z') || sf__is_digit(p[n])) n++;
    if (n >= 3 && strncmp(p + n - 3, "OFF", 3) == 0) return SF_MESH_OFF;
    return SF_MESH_OBJ;
}

SFDEF sf_result sf_mesh_load_memory(sf_context *ctx, const void *data, size_t size, const char *name,
                                    const sf_mesh_load_options *opts, sf_mesh *out, sf_mesh_load_report *report)
{
    sf_mesh_load_options z;
    sf_mesh_format fmt;
    sf__scan s;
    sf__mb b;
    char *copy;
    sf_result r;
    memset(&z, 0, sizeof z);
    if (!opts) opts = &z;
    if (!name) name = "(memory)";
    memset(out, 0, sizeof *out);
    if (report) memset(report, 0, sizeof *report);
    if (!data && size) return sf_error(ctx, SF_ERR_INVALID, "%s: no data", name);
    /* the text scanner works on a NUL-terminated copy, so no read can run past the end */
    copy = (char *)sf__alloc(ctx, size + 1, 1);
    if (!copy) return SF_ERR_NOMEM;
    if (size) memcpy(copy, data, size);
    copy[size] = 0;
    fmt = opts->format != SF_MESH_AUTO ? opts->format : sf_mesh_format_from_name(name);
    if (fmt == SF_MESH_AUTO) fmt = sf__sniff_format(copy);
    if (fmt != SF_MESH_PLY && memchr(copy, 0, size)) {
        unsigned long at = (unsigned long)((const char *)memchr(copy, 0, size) - copy);
        SF_FREE(copy);
        return sf_error(ctx, SF_ERR_FORMAT, "%s: byte %lu: a NUL byte in a text file", name, at);
    }
    memset(&s, 0, sizeof s);
    s.p = s.base = copy;
    s.line = 1;
    s.name = name;
    s.ctx = ctx;
    s.hash_comments = fmt != SF_MESH_PLY;
    sf__mb_init(&b);
    b.drop_invalid = opts->drop_invalid_faces;
    if (fmt == SF_MESH_OBJ) r = sf__load_obj(&s, &b);
    else if (fmt == SF_MESH_OFF) r = sf__load_off(&s, &b, size);
    else if (fmt == SF_MESH_PLY) r = sf__load_ply(&s, (const unsigned char *)data, size, &b);
    else if (fmt == SF_MESH_XYZ) r = sf__load_xyz(&s, &b);
    else r = sf_error(ctx, SF_ERR_INVALID, "%s: unknown mesh format", name);
    if (r == SF_OK && b.pos.n == 0) r = sf_error(ctx, SF_ERR_FORMAT, "%s: no vertices", name);
    if (r == SF_OK) {
        if (report) *report = b.rep;
        r = sf__mb_finish(ctx, &b, out);
    }
    sf__mb_free(&b);
    SF_FREE(copy);
    return r;
}

SFDEF sf_result sf_mesh_validate(sf_context *ctx, const sf_mesh *m)
{
    int i;
    if (m->n_vertices < 0 || m->n_faces < 0 || (m->n_vertices && !m->positions) || (m->n_faces && !m->faces))
        return sf_error(ctx, SF_ERR_INVALID, "mesh: bad counts or missing arrays");
    for (i = 0; i < 3 * m->n_vertices; i++)
        if (!(fabsf(m->positions[i]) <= FLT_MAX))
            return sf_error(ctx, SF_ERR_RANGE, "mesh: vertex %d has a NaN or infinite coordinate", i / 3);
    for (i = 0; i < 3 * m->n_faces; i++)
        if (m->faces[i] < 0 || m->faces[i] >= m->n_vertices)
            return sf_error(ctx, SF_ERR_RANGE, "mesh: face %d uses vertex %d, outside [0, %d)", i / 3, m->faces[i], m->n_vertices);
    return SF_OK;
}

static void sf__out_u32(sf__out *o, uint32_t u, int big)
{
    unsigned char b[4];
    int i;
    for (i = 0; i < 4; i++) b[big ? 3 - i : i] = (unsigned char)(u >> (8 * i));
    sf__out_bytes(o, b, 4);
}

static void sf__out_f32(sf__out *o, float f, int big)
{
    uint32_t u;
    memcpy(&u, &f, 4);
    sf__out_u32(o, u, big);
}

SFDEF sf_result sf_mesh_save_to_func(sf_context *ctx, const sf_mesh *m, const sf_mesh_save_options *opts,
                                     sf_write_fn fn, void *user)
{
    sf_mesh_save_options z;
    sf__out *o;
    sf_result r;
    int i, k, failed;
    memset(&z, 0, sizeof z);
    if (!opts) opts = &z;
    if ((r = sf_mesh_validate(ctx, m)) != SF_OK) return r;
    if (opts->format == SF_MESH_AUTO) return sf_error(ctx, SF_ERR_INVALID, "sf_mesh_save_to_func: no format given");
    o = (sf__out *)sf__alloc(ctx, 1, sizeof *o);
    if (!o) return SF_ERR_NOMEM;
    o->fn = fn; o->user = user; o->len = 0; o->failed = 0;
    if (opts->format == SF_MESH_OBJ) {
        sf__out_str(o, "# written by shapeflow " SF_VERSION "\n");
        for (i = 0; i < m->n_vertices; i++) {
            sf__out_str(o, "v");
            for (k = 0; k < 3; k++) { sf__out_str(o, " "); sf__out_float(o, m->positions[3 * i + k]); }
            if (m->colors)
                for (k = 0; k < 3; k++) { sf__out_str(o, " "); sf__out_float(o, m->colors[4 * i + k] / 255.0f); }
            sf__out_str(o, "\n");
        }
        for (i = 0; m->normals && i < m->n_vertices; i++) {
            sf__out_str(o, "vn");
            for (k = 0; k < 3; k++) { sf__out_str(o, " "); sf__out_float(o, m->normals[3 * i + k]); }
            sf__out_str(o, "\n");
        }
        for (i = 0; i < m->n_faces; i++) {
            sf__out_str(o, "f");
            for (k = 0; k < 3; k++) {
                sf__out_str(o, " ");
                sf__out_int(o, m->faces[3 * i + k] + 1);
                if (m->normals) { sf__out_str(o, "//"); sf__out_int(o, m->faces[3 * i + k] + 1); }
            }
            sf__out_str(o, "\n");
        }
    } else if (opts->format == SF_MESH_OFF) {
        sf__out_str(o, m->colors && m->normals ? "CNOFF\n" : m->colors ? "COFF\n" : m->normals ? "NOFF\n" : "OFF\n");
        sf__out_int(o, m->n_vertices); sf__out_str(o, " "); sf__out_int(o, m->n_faces); sf__out_str(o, " 0\n");
        for (i = 0; i < m->n_vertices; i++) {
            for (k = 0; k < 3; k++) { if (k) sf__out_str(o, " "); sf__out_float(o, m->positions[3 * i + k]); }
            for (k = 0; m->normals && k < 3; k++) { sf__out_str(o, " "); sf__out_float(o, m->normals[3 * i + k]); }
            for (k = 0; m->colors && k < 4; k++) { sf__out_str(o, " "); sf__out_int(o, m->colors[4 * i + k]); }
            sf__out_str(o, "\n");
        }
        for (i = 0; i < m->n_faces; i++) {
            sf__out_str(o, "3");
            for (k = 0; k < 3; k++) { sf__out_str(o, " "); sf__out_int(o, m->faces[3 * i + k]); }
            sf__out_str(o, "\n");
        }
    } else if (opts->format == SF_MESH_PLY) {
        int bin = !opts->ascii, big = opts->big_endian;
        sf__out_str(o, "ply\nformat ");
        sf__out_str(o, !bin ? "ascii 1.0\n" : big ? "binary_big_endian 1.0\n" : "binary_little_endian 1.0\n");
        sf__out_str(o, "comment written by shapeflow " SF_VERSION "\nelement vertex ");
        sf__out_int(o, m->n_vertices);
        sf__out_str(o, "\nproperty float x\nproperty float y\nproperty float z\n");
        if (m->normals) sf__out_str(o, "property float nx\nproperty float ny\nproperty float nz\n");
        if (m->colors) sf__out_str(o, "property uchar red\nproperty uchar green\nproperty uchar blue\nproperty uchar alpha\n");
        sf__out_str(o, "element face ");
        sf__out_int(o, m->n_faces);
        sf__out_str(o, "\nproperty list uchar int vertex_indices\nend_header\n");
        for (i = 0; i < m->n_vertices; i++) {
            if (bin) {
                for (k = 0; k < 3; k++) sf__out_f32(o, m->positions[3 * i + k], big);
                for (k = 0; m->normals && k < 3; k++) sf__out_f32(o, m->normals[3 * i + k], big);
                if (m->colors) sf__out_bytes(o, m->colors + 4 * i, 4);
            } else {
                for (k = 0; k < 3; k++) { if (k) sf__out_str(o, " "); sf__out_float(o, m->positions[3 * i + k]); }
                for (k = 0; m->normals && k < 3; k++) { sf__out_str(o, " "); sf__out_float(o, m->normals[3 * i + k]); }
                for (k = 0; m->colors && k < 4; k++) { sf__out_str(o, " "); sf__out_int(o, m->colors[4 * i + k]); }
                sf__out_str(o, "\n");
            }
        }
        for (i = 0; i < m->n_faces; i++) {
            if (bin) {
                unsigned char three = 3;
                sf__out_bytes(o, &three, 1);
                for (k = 0; k < 3; k++) sf__out_u32(o, (uint32_t)m->faces[3 * i + k], big);
            } else {
                sf__out_str(o, "3");
                for (k = 0; k < 3; k++) { sf__out_str(o, " "); sf__out_int(o, m->faces[3 * i + k]); }
                sf__out_str(o, "\n");
            }
        }
    } else if (opts->format == SF_MESH_XYZ) {
        for (i = 0; i < m->n_vertices; i++) {
            for (k = 0; k < 3; k++) { if (k) sf__out_str(o, " "); sf__out_float(o, m->positions[3 * i + k]); }
            for (k = 0; m->normals && k < 3; k++) { sf__out_str(o, " "); sf__out_float(o, m->normals[3 * i + k]); }
            sf__out_str(o, "\n");
        }
    } else {
        SF_FREE(o);
        return sf_error(ctx, SF_ERR_INVALID, "sf_mesh_save: unknown format");
    }
    sf__out_flush(o);
    failed = o->failed;
    SF_FREE(o);
    return failed ? sf_error(ctx, SF_ERR_IO, "mesh: write failed") : SF_OK;
}

#ifndef SF_NO_STDIO
SFDEF sf_result sf_mesh_load(sf_context *ctx, const char *path, const sf_mesh_load_options *opts, sf_mesh *out,
                             sf_mesh_load_report *report)
{
    unsigned char *buf;
    size_t size;
    sf_result r = sf_read_file(ctx, path, &buf, &size);
    memset(out, 0, sizeof *out);
    if (r != SF_OK) return r;
    r = sf_mesh_load_memory(ctx, buf, size, path, opts, out, report);
    SF_FREE(buf);
    return r;
}

typedef struct sf__mesh_save_args { const sf_mesh *m; sf_mesh_save_options opts; } sf__mesh_save_args;
static sf_result sf__produce_mesh(sf_context *ctx, sf_write_fn fn, void *fn_user, void *user)
{
    sf__mesh_save_args *a = (sf__mesh_save_args *)user;
    return sf_mesh_save_to_func(ctx, a->m, &a->opts, fn, fn_user);
}

SFDEF sf_result sf_mesh_save(sf_context *ctx, const char *path, const sf_mesh *m, const sf_mesh_save_options *opts)
{
    sf__mesh_save_args a;
    memset(&a, 0, sizeof a);
    if (opts) a.opts = *opts;
    a.m = m;
    if (a.opts.format == SF_MESH_AUTO) a.opts.format = sf_mesh_format_from_name(path);
    if (a.opts.format == SF_MESH_AUTO) return sf_error(ctx, SF_ERR_INVALID, "%s: cannot tell the mesh format from the name (.obj, .off, .ply, .xyz)", path);
    return sf_write_file_atomic(ctx, path, sf__produce_mesh, &a);
}
#endif

/* --- cleaning and geometry -------------------------------------------------------------------- */
static double sf__tri_cross(const float *pos, const int32_t *f, double n[3])
{
    const float *a = pos + 3 * f[0], *b = pos + 3 * f[1], *c = pos + 3 * f[2];
    double u[3], v[3];
    int k;
    for (k = 0; k < 3; k++) { u[k] = (double)b[k] - a[k]; v[k] = (double)c[k] - a[k]; }
    n[0] = u[1] * v[2] - u[2] * v[1];
    n[1] = u[2] * v[0] - u[0] * v[2];
    n[2] = u[0] * v[1] - u[1] * v[0];
    return sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2]); /* twice the area */
}

SFDEF sf_result sf_mesh_clean(sf_context *ctx, sf_mesh *m, int dry_run, int32_t *vertex_map, sf_mesh_clean_report *rep)
{
    sf_mesh_clean_report z;
    int32_t *map;
    int i, nf = 0, nv = 0, had_faces = m->n_faces > 0, old_nv = m->n_vertices;
    if (!rep) rep = &z;
    memset(rep, 0, sizeof *rep);
    map = (int32_t *)sf__alloc(ctx, (size_t)m->n_vertices + 1, sizeof(int32_t));
    if (!map) return SF_ERR_NOMEM;
    for (i = 0; i < m->n_vertices; i++) map[i] = had_faces ? -1 : i;
    for (i = 0; i < m->n_faces; i++) {
        const int32_t *f = m->faces + 3 * i;
        double n[3];
        int k, bad = 0;
        for (k = 0; k < 3; k++) bad |= f[k] < 0 || f[k] >= m->n_vertices;
        if (bad) { rep->faces_out_of_range++; continue; }
        if (f[0] == f[1] || f[1] == f[2] || f[0] == f[2]) { rep->faces_repeated_vertex++; continue; }
        if (sf__tri_cross(m->positions, f, n) == 0.0) { rep->faces_zero_area++; continue; }
        for (k = 0; k < 3; k++) map[f[k]] = 0; /* referenced */
        if (!dry_run) memmove(m->faces + 3 * nf, f, 3 * sizeof(int32_t));
        nf++;
    }
    for (i = 0; i < m->n_vertices; i++) {
        if (map[i] < 0) { rep->vertices_unreferenced++; continue; }
        map[i] = nv++;
    }
    if (!dry_run) {
        for (i = 0; i < m->n_vertices; i++) {
            int j = map[i];
            if (j < 0 || j == i) continue;
            memcpy(m->positions + 3 * j, m->positions + 3 * i, 3 * sizeof(float));
            if (m->normals) memcpy(m->normals + 3 * j, m->normals + 3 * i, 3 * sizeof(float));
            if (m->colors) memcpy(m->colors + 4 * j, m->colors + 4 * i, 4);
        }
        for (i = 0; i < 3 * nf; i++) m->faces[i] = map[m->faces[i]];
        m->n_faces = nf;
        m->n_vertices = nv;
    }
    if (vertex_map) memcpy(vertex_map, map, sizeof(int32_t) * (size_t)old_nv);
    SF_FREE(map);
    return SF_OK;
}

SFDEF sf_result sf_mesh_compute_normals(sf_context *ctx, sf_mesh *m)
{
    double *acc;
    int i, k;
    sf_result r = sf_mesh_validate(ctx, m);
    if (r != SF_OK) return r;
    acc = (double *)sf__calloc(ctx, (size_t)m->n_vertices * 3 + 1, sizeof(double));
    if (!acc) return SF_ERR_NOMEM;
    if (!m->normals) m->normals = (float *)sf__alloc(ctx, (size_t)m->n_vertices * 3 + 1, sizeof(float));
    if (!m->normals) { SF_FREE(acc); return SF_ERR_NOMEM; }
    for (i = 0; i < m->n_faces; i++) {
        double n[3];
        sf__tri_cross(m->positions, m->faces + 3 * i, n); /* length = 2 area: area weighting */
        for (k = 0; k < 3; k++) {
            double *a = acc + 3 * m->faces[3 * i + k];
            a[0] += n[0]; a[1] += n[1]; a[2] += n[2];
        }
    }
    for (i = 0; i < m->n_vertices; i++) {
        double *a = acc + 3 * i, l = sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2]);
        for (k = 0; k < 3; k++) m->normals[3 * i + k] = l > 0 ? (float)(a[k] / l) : 0.0f;
    }
    SF_FREE(acc);
    return SF_OK;
}

SFDEF void sf_mesh_bounds(const sf_mesh *m, float lo[3], float hi[3])
{
    int i, k;
    for (k = 0; k < 3; k++) { lo[k] = m->n_vertices ? FLT_MAX : 0; hi[k] = m->n_vertices ? -FLT_MAX : 0; }
    for (i = 0; i < m->n_vertices; i++)
        for (k = 0; k < 3; k++) {
            float v = m->positions[3 * i + k];
            if (v < lo[k]) lo[k] = v;
            if (v > hi[k]) hi[k] = v;
        }
}

SFDEF double sf_mesh_area(const sf_mesh *m)
{
    double a = 0, n[3];
    int i;
    for (i = 0; i < m->n_faces; i++) a += 0.5 * sf__tri_cross(m->positions, m->faces + 3 * i, n);
    return a;
}

SFDEF sf_result sf_mesh_normalize(sf_context *ctx, sf_mesh *m, float center[3], float *scale)
{
    double c[3] = {0, 0, 0}, area = 0, n[3], s;
    int i, k;
    sf_result r = sf_mesh_validate(ctx, m);
    if (r != SF_OK) return r;
    for (i = 0; i < m->n_faces; i++) {
        const int32_t *f = m->faces + 3 * i;
        double a = 0.5 * sf__tri_cross(m->positions, f, n);
        area += a;
        for (k = 0; k < 3; k++)
            c[k] += a * ((double)m->positions[3 * f[0] + k] + m->positions[3 * f[1] + k] + m->positions[3 * f[2] + k]) / 3.0;
    }
    if (!(area > 0)) return sf_error(ctx, SF_ERR_RANGE, "sf_mesh_normalize: the mesh has no area");
    s = 1.0 / sqrt(area);
    for (k = 0; k < 3; k++) c[k] /= area;
    for (i = 0; i < m->n_vertices; i++)
        for (k = 0; k < 3; k++) m->positions[3 * i + k] = (float)(((double)m->positions[3 * i + k] - c[k]) * s);
    if (center) for (k = 0; k < 3; k++) center[k] = (float)c[k];
    if (scale) *scale = (float)s;
    return SF_OK;
}

static int sf__cmp_i32(const void *a, const void *b)
{
    int32_t x = *(const int32_t *)a, y = *(const int32_t *)b;
    return x < y ? -1 : x > y;
}

/* Directed adjacency with multiplicity: every face side (a, b) appears in rows a and b. Rows
   are sorted, so a neighbor repeated k times is an edge shared by k faces. */
static sf_result sf__mesh_half_edges(sf_context *ctx, const sf_mesh *m, int32_t **offsets, int32_t **adj)
{
    int32_t *off, *nb, *fill;
    int i, k, nv = m->n_vertices;
    sf_result r = sf_mesh_validate(ctx, m);
    *offsets = *adj = NULL;
    if (r != SF_OK) return r;
    off = (int32_t *)sf__calloc(ctx, (size_t)nv + 1, sizeof(int32_t));
    nb = (int32_t *)sf__alloc(ctx, (size_t)m->n_faces * 6 + 1, sizeof(int32_t));
    fill = (int32_t *)sf__alloc(ctx, (size_t)nv + 1, sizeof(int32_t));
    if (!off || !nb || !fill) { SF_FREE(off); SF_FREE(nb); SF_FREE(fill); return SF_ERR_NOMEM; }
    for (i = 0; i < m->n_faces; i++)
        for (k = 0; k < 3; k++) off[m->faces[3 * i + k] + 1] += 2;
    for (i = 0; i < nv; i++) off[i + 1] += off[i];
    memcpy(fill, off, sizeof(int32_t) * (size_t)nv);
    for (i = 0; i < m->n_faces; i++)
        for (k = 0; k < 3; k++) {
            int32_t a = m->faces[3 * i + k], b = m->faces[3 * i + (k + 1) % 3];
            nb[fill[a]++] = b;
            nb[fill[b]++] = a;
        }
    for (i = 0; i < nv; i++) qsort(nb + off[i], (size_t)(off[i + 1] - off[i]), sizeof(int32_t), sf__cmp_i32);
    SF_FREE(fill);
    *offsets = off;
    *adj = nb;
    return SF_OK;
}

SFDEF sf_result sf_mesh_edges_build(sf_context *ctx, const sf_mesh *m, sf_mesh_edges *out)
{
    int32_t *off, *nb;
    int i, j, ne = 0;
    sf_result r = sf__mesh_half_edges(ctx, m, &off, &nb);
    memset(out, 0, sizeof *out);
    if (r != SF_OK) return r;
    for (i = 0; i < m->n_vertices; i++)
        for (j = off[i]; j < off[i + 1]; j++)
            if (nb[j] > i && nb[j] != i && (j == off[i] || nb[j] != nb[j - 1])) ne++;
    out->vertices = (int32_t *)sf__alloc(ctx, (size_t)ne * 2 + 1, sizeof(int32_t));
    out->face_count = (int32_t *)sf__alloc(ctx, (size_t)ne + 1, sizeof(int32_t));
    if (!out->vertices || !out->face_count) { SF_FREE(off); SF_FREE(nb); sf_mesh_edges_free(out); return SF_ERR_NOMEM; }
    for (i = 0; i < m->n_vertices; i++)
        for (j = off[i]; j < off[i + 1]; j++)
            if (nb[j] > i && (j == off[i] || nb[j] != nb[j - 1])) {
                int c = 1;
                while (j + c < off[i + 1] && nb[j + c] == nb[j]) c++;
                out->vertices[2 * out->n_edges] = i;
                out->vertices[2 * out->n_edges + 1] = nb[j];
                out->face_count[out->n_edges++] = c;
            }
    SF_FREE(off);
    SF_FREE(nb);
    return SF_OK;
}

SFDEF void sf_mesh_edges_free(sf_mesh_edges *e)
{
    SF_FREE(e->vertices);
    SF_FREE(e->face_count);
    memset(e, 0, sizeof *e);
}

static int sf__edge_find(const sf_mesh_edges *e, int32_t u, int32_t v)
{
    int lo = 0, hi = e->n_edges - 1;
    if (u > v) { int32_t t = u; u = v; v = t; }
    while (lo <= hi) {
        int mid = (lo + hi) / 2;
        int32_t a = e->vertices[2 * mid], b = e->vertices[2 * mid + 1];
        if (a == u && b == v) return mid;
        if (a < u || (a == u && b < v)) lo = mid + 1; else hi = mid - 1;
    }
    return -1;
}

SFDEF sf_result sf_mesh_subdivide(sf_context *ctx, sf_mesh *m)
{
    sf_mesh_edges e;
    sf_mesh out;
    int f, k, nv;
    sf_result r;
    if ((r = sf_mesh_validate(ctx, m)) != SF_OK) return r;
    if (m->n_faces < 1) return sf_error(ctx, SF_ERR_INVALID, "subdivide: the mesh has no faces");
    if ((size_t)m->n_faces * 4 > SF_MESH_MAX_ELEMENTS) return sf_error(ctx, SF_ERR_RANGE, "subdivide: %d faces would exceed the element limit", m->n_faces * 4);
    if ((r = sf_mesh_edges_build(ctx, m, &e)) != SF_OK) return r;
    nv = m->n_vertices + e.n_edges;
    if ((r = sf_mesh_alloc(ctx, &out, nv, 4 * m->n_faces, m->normals != NULL, m->colors != NULL)) != SF_OK) { sf_mesh_edges_free(&e); return r; }
    memcpy(out.positions, m->positions, sizeof(float) * 3 * (size_t)m->n_vertices);
    if (m->colors) memcpy(out.colors, m->colors, 4 * (size_t)m->n_vertices);
    for (k = 0; k < e.n_edges; k++) {
        int32_t a = e.vertices[2 * k], b = e.vertices[2 * k + 1], c;
        size_t v = (size_t)m->n_vertices + k;
        for (c = 0; c < 3; c++) out.positions[3 * v + c] = 0.5f * (m->positions[3 * (size_t)a + c] + m->positions[3 * (size_t)b + c]);
        if (m->colors)
            for (c = 0; c < 4; c++) out.colors[4 * v + c] = (unsigned char)((m->colors[4 * (size_t)a + c] + m->colors[4 * (size_t)b + c] + 1) / 2);
    }
    for (f = 0; f < m->n_faces; f++) {
        const int32_t *t = m->faces + 3 * (size_t)f;
        int32_t mid[3], *o = out.faces + 12 * (size_t)f;
        for (k = 0; k < 3; k++) {
            int ei = sf__edge_find(&e, t[k], t[(k + 1) % 3]);
            mid[k] = ei >= 0 ? m->n_vertices + ei : t[k];   /* a degenerate edge (u, u) has no midpoint */
        }
        /* corner triangles keep the face's orientation; the middle one too */
        o[0] = t[0]; o[1] = mid[0]; o[2] = mid[2];
        o[3] = t[1]; o[4] = mid[1]; o[5] = mid[0];
        o[6] = t[2]; o[7] = mid[2]; o[8] = mid[1];
        o[9] = mid[0]; o[10] = mid[1]; o[11] = mid[2];
    }
    sf_mesh_edges_free(&e);
    if (out.normals && (r = sf_mesh_compute_normals(ctx, &out)) != SF_OK) { sf_mesh_free(&out); return r; }
    sf_mesh_free(m);
    *m = out;
    return SF_OK;
}

SFDEF sf_result sf_mesh_graph(sf_context *ctx, const sf_mesh *m, sf_graph *g)
{
    int32_t *off, *nb;
    int i, j, n = 0;
    sf_result r = sf__mesh_half_edges(ctx, m, &off, &nb);
    memset(g, 0, sizeof *g);
    if (r != SF_OK) return r;
    /* compact each row to unique neighbors (self loops of degenerate faces dropped) */
    for (i = 0; i < m->n_vertices; i++) {
        int start = n;
        for (j = off[i]; j < off[i + 1]; j++)
            if (nb[j] != i && (n == start || nb[n - 1] != nb[j])) nb[n++] = nb[j];
        off[i] = start;
    }
    off[m->n_vertices] = n;
    g->n_nodes = m->n_vertices;
    g->offsets = off;
    g->adj = nb;
    g->weights = (double *)sf__alloc(ctx, (size_t)n + 1, sizeof(double));
    if (!g->weights) { sf_graph_free(g); return SF_ERR_NOMEM; }
    for (i = 0; i < m->n_vertices; i++)
        for (j = off[i]; j < off[i + 1]; j++) {
            const float *a = m->positions + 3 * i, *b = m->positions + 3 * nb[j];
            double dx = (double)a[0] - b[0], dy = (double)a[1] - b[1], dz = (double)a[2] - b[2];
            g->weights[j] = sqrt(dx * dx + dy * dy + dz * dz);
        }
    return SF_OK;
}

SFDEF void sf_graph_free(sf_graph *g)
{
    SF_FREE(g->offsets);
    SF_FREE(g->adj);
    SF_FREE(g->weights);
    memset(g, 0, sizeof *g);
}

SFDEF sf_result sf_graph_components(sf_context *ctx, const sf_graph *g, int32_t *comp, int *n_components)
{
    int32_t *queue = (int32_t *)sf__alloc(ctx, (size_t)g->n_nodes + 1, sizeof(int32_t));
    int v, nc = 0;
    if (!queue) return SF_ERR_NOMEM;
    for (v = 0; v < g->n_nodes; v++) comp[v] = -1;
    for (v = 0; v < g->n_nodes; v++) {
        int head = 0, tail = 0;
        if (comp[v] >= 0) continue;
        comp[v] = nc;
        queue[tail++] = v;
        while (head < tail) {
            int u = queue[head++], j;
            for (j = g->offsets[u]; j < g->offsets[u + 1]; j++)
                if (comp[g->adj[j]] < 0) { comp[g->adj[j]] = nc; queue[tail++] = g->adj[j]; }
        }
        nc++;
    }
    SF_FREE(queue);
    *n_components = nc;
    return SF_OK;
}

SFDEF double sf_mesh_mean_edge_length(sf_context *ctx, const sf_mesh *m)
{
    sf_graph g;
    double s = 0;
    int j;
    if (sf_mesh_graph(ctx, m, &g) != SF_OK) return 0.0;
    for (j = 0; j < g.offsets[g.n_nodes]; j++) s += g.weights[j];
    s = g.offsets[g.n_nodes] ? s / g.offsets[g.n_nodes] : 0.0; /* each edge counted twice: same mean */
    sf_graph_free(&g);
    return s;
}

SFDEF sf_result sf_mesh_sample_surface(sf_context *ctx, const sf_mesh *m, int n, sf_rng *rng, sf_surface_sample *out)
{
    double *cdf, total = 0, nrm[3];
    int i, k;
    sf_result r = sf_mesh_validate(ctx, m);
    if (r != SF_OK) return r;
    if (n < 0) return sf_error(ctx, SF_ERR_INVALID, "sf_mesh_sample_surface: negative count");
    cdf = (double *)sf__alloc(ctx, (size_t)m->n_faces + 1, sizeof(double));
    if (!cdf) return SF_ERR_NOMEM;
    for (i = 0; i < m->n_faces; i++) { total += sf__tri_cross(m->positions, m->faces + 3 * i, nrm); cdf[i] = total; }
    if (!(total > 0)) { SF_FREE(cdf); return sf_error(ctx, SF_ERR_RANGE, "sf_mesh_sample_surface: the mesh has no area"); }
    for (i = 0; i < n; i++) {
        double u = sf_rng_uniform_double(rng) * total, r1, r2;
        int lo = 0, hi = m->n_faces - 1;
        const int32_t *f;
        while (lo < hi) { int mid = (lo + hi) / 2; if (cdf[mid] > u) hi = mid; else lo = mid + 1; }
        /* cdf[lo - 1] <= u < cdf[lo]: face lo has positive area */
        f = m->faces + 3 * lo;
        /* uniform on the triangle: sqrt warp of the unit square */
        r1 = sqrt(sf_rng_uniform_double(rng));
        r2 = sf_rng_uniform_double(rng);
        out[i].face = lo;
        out[i].bary[0] = (float)(1 - r1);
        out[i].bary[1] = (float)(r1 * (1 - r2));
        out[i].bary[2] = (float)(r1 * r2);
        for (k = 0; k < 3; k++)
            out[i].point[k] = out[i].bary[0] * m->positions[3 * f[0] + k] + out[i].bary[1] * m->positions[3 * f[1] + k] +
                              out[i].bary[2] * m->positions[3 * f[2] + k];
    }
    SF_FREE(cdf);
    return SF_OK;
}

/* ============================================================================================== */
/* === geodesics & patches ====================================================================== */
/* ============================================================================================== */

/* An indexed binary min-heap of graph nodes keyed by key[v], then lab[v] (if given), then v:
   one entry per node, decrease-key in place. */
typedef struct sf__heap {
    int32_t *items;            /* (n) nodes */
    int32_t *pos;              /* (n) position in items, -1 when not in the heap */
    int size;
    const double *key;
    const int32_t *lab;
} sf__heap;

static int sf__heap_less(const sf__heap *h, int32_t a, int32_t b)
{
    if (h->key[a] != h->key[b]) return h->key[a] < h->key[b];
    if (h->lab && h->lab[a] != h->lab[b]) return h->lab[a] < h->lab[b];
    return a < b;
}

static void sf__heap_up(sf__heap *h, int i)
{
    int32_t v = h->items[i];
    while (i > 0) {
        int parent = (i - 1) >> 1;
        int32_t pv = h->items[parent];
        if (!sf__heap_less(h, v, pv)) break;
        h->items[i] = pv;
        h->pos[pv] = i;
        i = parent;
    }
    h->items[i] = v;
    h->pos[v] = i;
}

static void sf__heap_down(sf__heap *h, int i)
{
    int32_t v = h->items[i];
    for (;;) {
        int c = 2 * i + 1;
        if (c >= h->size) break;
        if (c + 1 < h->size && sf__heap_less(h, h->items[c + 1], h->items[c])) c++;
        if (!sf__heap_less(h, h->items[c], v)) break;
        h->items[i] = h->items[c];
        h->pos[h->items[i]] = i;
        i = c;
    }
    h->items[i] = v;
    h->pos[v] = i;
}

/* Inserts v or moves it up after its key decreased. */
static void sf__heap_update(sf__heap *h, int32_t v)
{
    if (h->pos[v] < 0) {
        h->items[h->size] = v;
        h->pos[v] = h->size++;
    }
    sf__heap_up(h, h->pos[v]);
}

static int32_t sf__heap_pop(sf__heap *h)
{
    int32_t top = h->items[0];
    h->pos[top] = -1;
    if (--h->size > 0) {
        h->items[0] = h->items[h->size];
        sf__heap_down(h, 0);
    }
    return top;
}

/* A lazy min-heap of (distance, node) entries for the single-label searches (FPS fronts,
   center distances): no position array, a node may sit in it several times and stale entries
   are skipped when popped. Keys live in the entries, so sifting never chases pointers. */
typedef struct sf__lheap_entry { double key; int32_t v; } sf__lheap_entry;
typedef struct sf__lheap { sf__lheap_entry *e; size_t size, cap; } sf__lheap;

static int sf__lheap_push(sf__lheap *h, double key, int32_t v)
{
    size_t i;
    if (h->size == h->cap) {
        size_t cap = h->cap ? h->cap * 2 : 1024;
        sf__lheap_entry *e = (sf__lheap_entry *)SF_REALLOC(h->e, cap * sizeof *e);
        if (!e) return 0;
        h->e = e;
        h->cap = cap;
    }
    i = h->size++;
    while (i > 0) {
        size_t parent = (i - 1) >> 1;
        if (h->e[parent].key <= key) break;
        h->e[i] = h->e[parent];
        i = parent;
    }
    h->e[i].key = key;
    h->e[i].v = v;
    return 1;
}

static sf__lheap_entry sf__lheap_pop(sf__lheap *h)
{
    sf__lheap_entry top = h->e[0], last = h->e[--h->size];
    size_t i = 0, n = h->size;
    for (;;) {
        size_t c = 2 * i + 1;
        if (c >= n) break;
        if (c + 1 < n && h->e[c + 1].key < h->e[c].key) c++;
        if (h->e[c].key >= last.key) break;
        h->e[i] = h->e[c];
        i = c;
    }
    if (n) h->e[i] = last;
    return top;
}

static sf_result sf__check_graph(sf_context *ctx, const sf_graph *g, int need_weights)
{
    int v;
    if (!g || g->n_nodes < 0 || !g->offsets || (g->n_nodes && !g->adj) || (need_weights && !g->weights))
        return sf_error(ctx, SF_ERR_INVALID, "graph: missing arrays%s", need_weights ? " (or weights)" : "");
    if (g->offsets[0] != 0) return sf_error(ctx, SF_ERR_INVALID, "graph: offsets[0] must be 0");
    for (v = 0; v < g->n_nodes; v++) {
        int j;
        if (g->offsets[v + 1] < g->offsets[v]) return sf_error(ctx, SF_ERR_INVALID, "graph: offsets decrease at node %d", v);
        for (j = g->offsets[v]; j < g->offsets[v + 1]; j++) {
            if (g->adj[j] < 0 || g->adj[j] >= g->n_nodes) return sf_error(ctx, SF_ERR_RANGE, "graph: node %d has neighbor %d, outside [0, %d)", v, g->adj[j], g->n_nodes);
            if (need_weights && !(g->weights[j] >= 0 && g->weights[j] <= DBL_MAX))
                return sf_error(ctx, SF_ERR_RANGE, "graph: edge %d-%d has a negative or non-finite length", v, g->adj[j]);
        }
    }
    return SF_OK;
}

SFDEF sf_result sf_dijkstra(sf_context *ctx, const sf_graph *g, const int32_t *sources, int n_sources, double *dist, int32_t *nearest)
{
    sf__heap h;
    int32_t *lab, *mem;
    int i, n;
    sf_result r = sf__check_graph(ctx, g, 1);
    if (r != SF_OK) return r;
    n = g->n_nodes;
    if (n_sources < 0 || (n_sources && !sources)) return sf_error(ctx, SF_ERR_INVALID, "sf_dijkstra: bad sources");
    for (i = 0; i < n_sources; i++)
        if (sources[i] < 0 || sources[i] >= n) return sf_error(ctx, SF_ERR_RANGE, "sf_dijkstra: source %d is not a node (0..%d)", sources[i], n - 1);
    mem = (int32_t *)sf__alloc(ctx, (size_t)n * 3 + 1, sizeof(int32_t));
    if (!mem) return SF_ERR_NOMEM;
    h.items = mem; h.pos = mem + n; lab = mem + 2 * (size_t)n;
    h.size = 0; h.key = dist; h.lab = lab;
    for (i = 0; i < n; i++) { dist[i] = INFINITY; lab[i] = -1; h.pos[i] = -1; }
    for (i = 0; i < n_sources; i++)
        if (lab[sources[i]] < 0) { dist[sources[i]] = 0; lab[sources[i]] = i; sf__heap_update(&h, sources[i]); }
    /* keys are (distance, source index): the pair order makes ties go to the earlier source,
       also across zero-length edges */
    while (h.size) {
        int32_t u = sf__heap_pop(&h);
        int j;
        double du = dist[u];
        for (j = g->offsets[u]; j < g->offsets[u + 1]; j++) {
            int32_t v = g->adj[j];
            double nd = du + g->weights[j];
            if (nd < dist[v] || (nd == dist[v] && lab[u] < lab[v])) {
                dist[v] = nd;
                lab[v] = lab[u];
                sf__heap_update(&h, v);
            }
        }
    }
    if (nearest) memcpy(nearest, lab, sizeof(int32_t) * (size_t)n);
    SF_FREE(mem);
    return SF_OK;
}

/* Argmax tree over U for farthest point sampling: node i holds the best leaf of its subtree,
   best = larger U, then smaller index. */
typedef struct sf__maxtree { int32_t *t; int leaves; const double *u; } sf__maxtree;

static int32_t sf__maxtree_pick(const sf__maxtree *m, int32_t a, int32_t b)
{
    if (a < 0) return b;
    if (b < 0) return a;
    if (m->u[a] != m->u[b]) return m->u[a] > m->u[b] ? a : b;
    return a < b ? a : b;
}

/* After u[v] decreased: only the nodes v was winning can change, so the walk stops at the
   first node whose winner is another leaf and stays the same. */
static void sf__maxtree_update(sf__maxtree *m, int32_t v)
{
    int i = (m->leaves + v) >> 1;
    for (; i >= 1; i >>= 1) {
        int32_t old = m->t[i], w = sf__maxtree_pick(m, m->t[2 * i], m->t[2 * i + 1]);
        if (w == old && old != v) break;
        m->t[i] = w;
    }
}

/* One FPS run over g. Snapshots of the nearest-center labels are taken when the center count
   reaches snap_counts[s] (non-increasing order is not required). */
static sf_result sf__fps(sf_context *ctx, const sf_graph *g, int n_centers, int start, int32_t *centers, double *dist,
                         int32_t *nearest, const int *snap_counts, int n_snaps, int32_t **snaps)
{
    int n = g->n_nodes, i, k, s, leaves = 1, n_changed;
    double *u = dist;
    int32_t *lab = nearest, *mem, *changed;
    unsigned char *mark;
    sf__lheap h;
    sf__maxtree mt;
    sf_result r = SF_OK;
    if (n_centers < 1 || n_centers > n) return sf_error(ctx, SF_ERR_RANGE, "farthest point sampling: %d centers for %d vertices", n_centers, n);
    if (start < 0 || start >= n) return sf_error(ctx, SF_ERR_RANGE, "farthest point sampling: start vertex %d is not in [0, %d)", start, n);
    while (leaves < n) leaves <<= 1;
    mem = (int32_t *)sf__alloc(ctx, (size_t)n + 2 * (size_t)leaves + 1, sizeof(int32_t));
    mark = (unsigned char *)sf__calloc(ctx, (size_t)n + 1, 1);
    memset(&h, 0, sizeof h);
    if (!mem || !mark) { SF_FREE(mem); SF_FREE(mark); return SF_ERR_NOMEM; }
    changed = mem;
    mt.t = mem + n; mt.leaves = leaves; mt.u = u;
    for (i = 0; i < n; i++) { u[i] = INFINITY; lab[i] = -1; }
    for (i = 0; i < leaves; i++) mt.t[leaves + i] = i < n ? i : -1;
    for (i = leaves - 1; i >= 1; i--) mt.t[i] = sf__maxtree_pick(&mt, mt.t[2 * i], mt.t[2 * i + 1]);
    for (k = 0; k < n_centers && r == SF_OK; k++) {
        int32_t c = k == 0 ? start : mt.t[1];
        centers[k] = c;
        u[c] = 0;
        lab[c] = k;
        n_changed = 0;
        changed[n_changed++] = c;
        mark[c] = 1;
        if (!sf__lheap_push(&h, 0.0, c)) r = SF_ERR_NOMEM;
        /* the new center's front moves only where it improves the map: the old map stops it */
        while (h.size && r == SF_OK) {
            sf__lheap_entry top = sf__lheap_pop(&h);
            int32_t a = top.v;
            int j;
            if (top.key != u[a]) continue;   /* stale: improved again since it was pushed */
            for (j = g->offsets[a]; j < g->offsets[a + 1]; j++) {
                int32_t b = g->adj[j];
                double nd = top.key + g->weights[j];
                if (nd < u[b]) {
                    u[b] = nd;
                    lab[b] = k;
                    if (!mark[b]) { mark[b] = 1; changed[n_changed++] = b; }
                    if (!sf__lheap_push(&h, nd, b)) { r = SF_ERR_NOMEM; break; }
                }
            }
        }
        for (i = 0; i < n_changed; i++) { mark[changed[i]] = 0; sf__maxtree_update(&mt, changed[i]); }
        for (s = 0; s < n_snaps; s++)
            if (snap_counts[s] == k + 1) memcpy(snaps[s], lab, sizeof(int32_t) * (size_t)n);
    }
    SF_FREE(h.e);
    SF_FREE(mem);
    SF_FREE(mark);
    if (r != SF_OK) return sf_error(ctx, r, "farthest point sampling: out of memory");
    return SF_OK;
}

SFDEF sf_result sf_farthest_point_sampling(sf_context *ctx, const sf_graph *g, int n_centers, int start,
                                           int32_t *centers, double *dist, int32_t *nearest)
{
    double *d = dist;
    int32_t *lab = nearest;
    sf_result r = sf__check_graph(ctx, g, 1);
    if (r != SF_OK) return r;
    if (!d) d = (double *)sf__alloc(ctx, (size_t)g->n_nodes + 1, sizeof(double));
    if (!lab) lab = (int32_t *)sf__alloc(ctx, (size_t)g->n_nodes + 1, sizeof(int32_t));
    if (!d || !lab) r = SF_ERR_NOMEM;
    else r = sf__fps(ctx, g, n_centers, start, centers, d, lab, NULL, 0, NULL);
    if (!dist) SF_FREE(d);
    if (!nearest) SF_FREE(lab);
    return r;
}

/* Vertices grouped by label (counting sort, vertex order kept inside a group). */
static sf_result sf__group_by(sf_context *ctx, const int32_t *label, int n, int n_groups, int32_t **offsets, int32_t **members)
{
    int32_t *off = (int32_t *)sf__calloc(ctx, (size_t)n_groups + 2, sizeof(int32_t));
    int32_t *mem = (int32_t *)sf__alloc(ctx, (size_t)n + 1, sizeof(int32_t));
    int i;
    if (!off || !mem) { SF_FREE(off); SF_FREE(mem); return SF_ERR_NOMEM; }
    for (i = 0; i < n; i++) off[label[i] + 1]++;
    for (i = 0; i < n_groups; i++) off[i + 1] += off[i];
    for (i = 0; i < n; i++) mem[off[label[i]]++] = i;
    for (i = n_groups; i > 0; i--) off[i] = off[i - 1];
    off[0] = 0;
    *offsets = off;
    *members = mem;
    return SF_OK;
}

/* For each group q (vertices members[off[q]..off[q+1])), the sorted unique values of
   value_of(neighbors or the vertices themselves), skipping q itself when skip_self. Used for
   the patch graphs (values of the neighbors) and the overlap pairs (values of the members).
   One pass into a buffer as large as the visits, deduplicated by a stamp per value. */
static sf_result sf__group_values(sf_context *ctx, const sf_graph *g, const int32_t *off, const int32_t *members, int n_groups,
                                  const int32_t *value_of, int n_values, int use_neighbors, int skip_self,
                                  int32_t **out_off, int32_t **out_vals)
{
    size_t visits = use_neighbors ? (size_t)g->offsets[g->n_nodes] : (size_t)off[n_groups];
    int32_t *stamp = (int32_t *)sf__alloc(ctx, (size_t)n_values + 1, sizeof(int32_t));
    int32_t *ro = (int32_t *)sf__alloc(ctx, (size_t)n_groups + 1, sizeof(int32_t));
    int32_t *vals = (int32_t *)sf__alloc(ctx, visits + 1, sizeof(int32_t)), *shrunk;
    int q, i, j, at = 0;
    if (!stamp || !ro || !vals) { SF_FREE(stamp); SF_FREE(ro); SF_FREE(vals); return SF_ERR_NOMEM; }
    for (i = 0; i < n_values; i++) stamp[i] = -1;
    for (q = 0; q < n_groups; q++) {
        int start = at;
        ro[q] = at;
        for (i = off[q]; i < off[q + 1]; i++) {
            int v = members[i];
            if (use_neighbors) {
                for (j = g->offsets[v]; j < g->offsets[v + 1]; j++) {
                    int32_t val = value_of[g->adj[j]];
                    if ((skip_self && val == q) || stamp[val] == q) continue;
                    stamp[val] = q;
                    vals[at++] = val;
                }
            } else {
                int32_t val = value_of[v];
                if ((skip_self && val == q) || stamp[val] == q) continue;
                stamp[val] = q;
                vals[at++] = val;
            }
        }
        if (at - start > 1) qsort(vals + start, (size_t)(at - start), sizeof(int32_t), sf__cmp_i32);
    }
    ro[n_groups] = at;
    SF_FREE(stamp);
    shrunk = (int32_t *)SF_REALLOC(vals, sizeof(int32_t) * ((size_t)at + 1));
    *out_off = ro;
    *out_vals = shrunk ? shrunk : vals;
    return SF_OK;
}

SFDEF void sf_patch_hierarchy_free(sf_patch_hierarchy *h)
{
    int l;
    for (l = 0; l < h->n_levels; l++) {
        sf_patch_level *L = &h->levels[l];
        SF_FREE(L->centers);
        SF_FREE(L->patch_of_vertex);
        sf_graph_free(&L->graph);
        SF_FREE(L->overlap_fine);
        SF_FREE(L->overlap_coarse);
        SF_FREE(L->center_dist);
    }
    memset(h, 0, sizeof *h);
}

SFDEF sf_result sf_patch_hierarchy_build(sf_context *ctx, const sf_graph *g, const sf_patch_options *opts, sf_patch_hierarchy *h)
{
    sf_patch_options z;
    int counts[SF_MAX_PATCH_LEVELS], n_levels, l, i, n, start, nc;
    int32_t *comp = NULL, *snaps[SF_MAX_PATCH_LEVELS], *all_centers = NULL;
    double *dist = NULL;
    sf_result r = sf__check_graph(ctx, g, 1);
    memset(h, 0, sizeof *h);
    if (r != SF_OK) return r;
    memset(&z, 0, sizeof z);
    if (!opts) opts = &z;
    n = g->n_nodes;
    if (n < 1) return sf_error(ctx, SF_ERR_INVALID, "patches: the mesh has no vertices");
    n_levels = opts->n_levels ? opts->n_levels : 3;
    if (n_levels < 1 || n_levels > SF_MAX_PATCH_LEVELS)
        return sf_error(ctx, SF_ERR_RANGE, "patches: %d levels (1 to %d)", n_levels, SF_MAX_PATCH_LEVELS);
    for (l = 0; l < n_levels; l++) {
        static const int defaults[3] = {800, 200, 50};
        counts[l] = opts->counts[l] ? opts->counts[l] : (opts->n_levels == 0 ? defaults[l] : 0);
        if (counts[l] < 1) return sf_error(ctx, SF_ERR_RANGE, "patches: level %d asks for %d patches", l + 1, counts[l]);
        if (l && counts[l] > counts[l - 1])
            return sf_error(ctx, SF_ERR_RANGE, "patches: level %d asks for more patches (%d) than level %d (%d)", l + 1, counts[l], l, counts[l - 1]);
    }
    if (opts->use_start_vertex && (opts->start_vertex < 0 || opts->start_vertex >= n))
        return sf_error(ctx, SF_ERR_RANGE, "patches: start vertex %d is not in [0, %d)", opts->start_vertex, n);
    comp = (int32_t *)sf__alloc(ctx, (size_t)n, sizeof(int32_t));
    if (!comp) return SF_ERR_NOMEM;
    r = sf_graph_components(ctx, g, comp, &nc);
    SF_FREE(comp);
    if (r != SF_OK) return r;
    h->n_vertices = n;
    h->n_components = nc;
    h->n_levels = n_levels + 1;
    for (l = 0; l < n_levels; l++) {
        /* at most one patch per vertex, at least one per connected component */
        int want = counts[l];
        counts[l] = want > n ? n : want;
        if (counts[l] < nc) counts[l] = nc;
        h->levels[l + 1].requested = want;
        h->levels[l + 1].n_patches = counts[l];
        if (counts[l] != want) h->clamped = 1;
    }
    if (opts->use_start_vertex) start = opts->start_vertex;
    else { sf_rng rng; sf_rng_seed(&rng, opts->seed, 0x5eed); start = (int)sf_rng_below(&rng, (uint32_t)n); }
    /* level 0: the vertices themselves */
    h->levels[0].n_patches = h->levels[0].requested = n;
    h->levels[0].centers = (int32_t *)sf__alloc(ctx, (size_t)n, sizeof(int32_t));
    h->levels[0].patch_of_vertex = (int32_t *)sf__alloc(ctx, (size_t)n, sizeof(int32_t));
    h->levels[0].graph.offsets = (int32_t *)sf__alloc(ctx, (size_t)n + 1, sizeof(int32_t));
    h->levels[0].graph.adj = (int32_t *)sf__alloc(ctx, (size_t)g->offsets[n] + 1, sizeof(int32_t));
    for (l = 1; l <= n_levels; l++) {
        h->levels[l].centers = (int32_t *)sf__alloc(ctx, (size_t)counts[l - 1], sizeof(int32_t));
        snaps[l - 1] = h->levels[l].patch_of_vertex = (int32_t *)sf__alloc(ctx, (size_t)n, sizeof(int32_t));
        if (!h->levels[l].centers || !h->levels[l].patch_of_vertex) r = SF_ERR_NOMEM;
    }
    all_centers = (int32_t *)sf__alloc(ctx, (size_t)counts[0], sizeof(int32_t));
    dist = (double *)sf__alloc(ctx, (size_t)n, sizeof(double));
    comp = (int32_t *)sf__alloc(ctx, (size_t)n, sizeof(int32_t));
    if (r != SF_OK || !all_centers || !dist || !comp || !h->levels[0].centers || !h->levels[0].patch_of_vertex ||
        !h->levels[0].graph.offsets || !h->levels[0].graph.adj) { r = SF_ERR_NOMEM; goto done; }
    for (i = 0; i < n; i++) h->levels[0].centers[i] = h->levels[0].patch_of_vertex[i] = i;
    h->levels[0].graph.n_nodes = n;
    memcpy(h->levels[0].graph.offsets, g->offsets, sizeof(int32_t) * (size_t)(n + 1));
    memcpy(h->levels[0].graph.adj, g->adj, sizeof(int32_t) * (size_t)g->offsets[n]);
    /* one FPS run; each level's Voronoi cells are the nearest-center labels at its count */
    r = sf__fps(ctx, g, counts[0], start, all_centers, dist, comp, counts, n_levels, snaps);
    if (r != SF_OK) goto done;
    for (l = 1; l <= n_levels; l++) {
        sf_patch_level *L = &h->levels[l], *F = &h->levels[l - 1];
        int32_t *goff = NULL, *gmem = NULL;
        int q;
        memcpy(L->centers, all_centers, sizeof(int32_t) * (size_t)L->n_patches);
        if ((r = sf__group_by(ctx, L->patch_of_vertex, n, L->n_patches, &goff, &gmem)) != SF_OK) goto done;
        /* patch graph: neighbors' patches of each patch's vertices */
        L->graph.n_nodes = L->n_patches;
        r = sf__group_values(ctx, g, goff, gmem, L->n_patches, L->patch_of_vertex, L->n_patches, 1, 1,
                             &L->graph.offsets, &L->graph.adj);
        /* overlap pairs: the fine patches of each coarse patch's vertices */
        if (r == SF_OK) {
            int32_t *ooff = NULL, *ovals = NULL;
            r = sf__group_values(ctx, g, goff, gmem, L->n_patches, F->patch_of_vertex, F->n_patches, 0, 0, &ooff, &ovals);
            if (r == SF_OK) {
                L->n_overlap = ooff[L->n_patches];
                L->overlap_fine = ovals;
                L->overlap_coarse = (int32_t *)sf__alloc(ctx, (size_t)L->n_overlap + 1, sizeof(int32_t));
                if (!L->overlap_coarse) r = SF_ERR_NOMEM;
                for (q = 0; r == SF_OK && q < L->n_patches; q++)
                    for (i = ooff[q]; i < ooff[q + 1]; i++) L->overlap_coarse[i] = q;
            }
            SF_FREE(ooff);
        }
        SF_FREE(goff);
        SF_FREE(gmem);
        if (r != SF_OK) goto done;
    }
    if (!opts->skip_center_distances) r = sf_patch_hierarchy_center_distances(ctx, g, h);
done:
    SF_FREE(all_centers);
    SF_FREE(dist);
    SF_FREE(comp);
    if (r != SF_OK) sf_patch_hierarchy_free(h);
    return r;
}

/* Center distances: one Dijkstra per center of the finest coarse level, stopped once every
   center is settled; coarser levels reuse the top-left block (their centers are a prefix). */
typedef struct sf__cd_job {
    const sf_graph *g;
    const int32_t *centers;
    const int32_t *slot;       /* (V) center index of a vertex, or -1 */
    int n_centers, n_chunks;
    double *out;               /* (n_centers, n_centers) */
    int failed;
} sf__cd_job;

static void sf__cd_task(void *arg, int task)
{
    sf__cd_job *J = (sf__cd_job *)arg;
    int n = J->g->n_nodes, c0 = (int)((long long)J->n_centers * task / J->n_chunks),
        c1 = (int)((long long)J->n_centers * (task + 1) / J->n_chunks), c, i;
    double *dist = (double *)SF_MALLOC(sizeof(double) * (size_t)n);
    int32_t *touched = (int32_t *)SF_MALLOC(sizeof(int32_t) * (size_t)n);
    sf__lheap h;
    memset(&h, 0, sizeof h);
    if (!dist || !touched) { J->failed = 1; SF_FREE(dist); SF_FREE(touched); return; }
    for (i = 0; i < n; i++) dist[i] = INFINITY;
    for (c = c0; c < c1 && !J->failed; c++) {
        double *row = J->out + (size_t)c * J->n_centers;
        int settled = 0, n_touched = 0;
        for (i = 0; i < J->n_centers; i++) row[i] = INFINITY;
        h.size = 0;
        dist[J->centers[c]] = 0;
        touched[n_touched++] = J->centers[c];
        if (!sf__lheap_push(&h, 0.0, J->centers[c])) { J->failed = 1; break; }
        while (h.size) {
            sf__lheap_entry top = sf__lheap_pop(&h);
            int32_t u = top.v;
            int j;
            if (top.key != dist[u]) continue;     /* stale */
            if (J->slot[u] >= 0 && row[J->slot[u]] == INFINITY) {
                row[J->slot[u]] = top.key;
                if (++settled == J->n_centers) break;
            }
            for (j = J->g->offsets[u]; j < J->g->offsets[u + 1]; j++) {
                int32_t v = J->g->adj[j];
                double nd = top.key + J->g->weights[j];
                if (nd < dist[v]) {
                    if (dist[v] == INFINITY) touched[n_touched++] = v;
                    dist[v] = nd;
                    if (!sf__lheap_push(&h, nd, v)) { J->failed = 1; h.size = 0; break; }
                }
            }
        }
        for (i = 0; i < n_touched; i++) dist[touched[i]] = INFINITY;
    }
    SF_FREE(h.e);
    SF_FREE(dist);
    SF_FREE(touched);
}

SFDEF sf_result sf_patch_hierarchy_center_distances(sf_context *ctx, const sf_graph *g, sf_patch_hierarchy *h)
{
    sf__cd_job J;
    int32_t *slot;
    int l, i, j, nc;
    sf_result r = sf__check_graph(ctx, g, 1);
    if (r != SF_OK) return r;
    if (h->n_levels < 2) return SF_OK;
    if (g->n_nodes != h->n_vertices) return sf_error(ctx, SF_ERR_INVALID, "center distances: the graph is not the hierarchy's");
    nc = h->levels[1].n_patches;
    for (l = 1; l < h->n_levels; l++) {
        SF_FREE(h->levels[l].center_dist);
        h->levels[l].center_dist = (double *)sf__alloc(ctx, (size_t)h->levels[l].n_patches * h->levels[l].n_patches + 1, sizeof(double));
        if (!h->levels[l].center_dist) return SF_ERR_NOMEM;
    }
    slot = (int32_t *)sf__alloc(ctx, (size_t)g->n_nodes + 1, sizeof(int32_t));
    if (!slot) return SF_ERR_NOMEM;
    for (i = 0; i < g->n_nodes; i++) slot[i] = -1;
    for (i = 0; i < nc; i++) slot[h->levels[1].centers[i]] = i;
    J.g = g; J.centers = h->levels[1].centers; J.slot = slot; J.n_centers = nc;
    J.n_chunks = nc < 32 ? nc : 32;     /* fixed split: the same results for any thread count */
    J.out = h->levels[1].center_dist;
    J.failed = 0;
    sf_parallel_run(ctx, J.n_chunks, sf__cd_task, &J);
    SF_FREE(slot);
    if (J.failed) return sf_error(ctx, SF_ERR_NOMEM, "center distances: out of memory");
    /* the two runs of a pair may differ in the last bit: keep the smaller, exactly symmetric */
    for (i = 0; i < nc; i++)
        for (j = i + 1; j < nc; j++) {
            double *a = &J.out[(size_t)i * nc + j], *b = &J.out[(size_t)j * nc + i];
            if (*b < *a) *a = *b; else *b = *a;
        }
    for (l = 2; l < h->n_levels; l++) {
        int m = h->levels[l].n_patches;
        for (i = 0; i < m; i++) memcpy(h->levels[l].center_dist + (size_t)i * m, J.out + (size_t)i * nc, sizeof(double) * (size_t)m);
    }
    return SF_OK;
}

/* ============================================================================================== */
/* === voxels, FFD, flow fitting, ray casting, marching cubes =================================== */
/* ============================================================================================== */

static int sf__finite3(const float *p) { return isfinite(p[0]) && isfinite(p[1]) && isfinite(p[2]); }

static sf_result sf__check_points(sf_context *ctx, const char *who, const float *p, int n)
{
    int i;
    if (n < 0 || (n > 0 && !p)) return sf_error(ctx, SF_ERR_INVALID, "%s: no points", who);
    for (i = 0; i < n; i++)
        if (!sf__finite3(p + 3 * (size_t)i)) return sf_error(ctx, SF_ERR_INVALID, "%s: point %d is not finite", who, i);
    return SF_OK;
}

static sf_result sf__check_cube(sf_context *ctx, const char *who, int res, const sf_cube *c)
{
    int k;
    if (res < 1 || res > SF_VOXEL_MAX_RES)
        return sf_error(ctx, SF_ERR_RANGE, "%s: resolution %d outside [1, %d]", who, res, SF_VOXEL_MAX_RES);
    for (k = 0; k < 3; k++)
        if (!isfinite(c->lo[k]) || !isfinite(c->hi[k]) || !(c->hi[k] > c->lo[k]))
            return sf_error(ctx, SF_ERR_INVALID, "%s: the cube [lo, hi] is empty or not finite on axis %d", who, k);
    return SF_OK;
}

SFDEF sf_result sf_shape_cube(sf_context *ctx, const float *p, int n, float margin, sf_cube *out)
{
    double lo[3], hi[3], ext = 0, m = margin == 0 ? SF_CUBE_DEFAULT_MARGIN : margin < 0 ? 0 : margin;
    int i, k;
    sf_result r = sf__check_points(ctx, "shape cube", p, n);
    if (r != SF_OK) return r;
    if (n < 1) return sf_error(ctx, SF_ERR_INVALID, "shape cube: no points");
    if (!isfinite(m)) return sf_error(ctx, SF_ERR_INVALID, "shape cube: margin is not finite");
    for (k = 0; k < 3; k++) lo[k] = hi[k] = p[k];
    for (i = 1; i < n; i++)
        for (k = 0; k < 3; k++) {
            double v = p[3 * (size_t)i + k];
            if (v < lo[k]) lo[k] = v;
            if (v > hi[k]) hi[k] = v;
        }
    for (k = 0; k < 3; k++) if (hi[k] - lo[k] > ext) ext = hi[k] - lo[k];
    if (!(ext > 0)) return sf_error(ctx, SF_ERR_INVALID, "shape cube: all points are equal (zero extent)");
    for (k = 0; k < 3; k++) {
        double c = 0.5 * (lo[k] + hi[k]), half = 0.5 * ext * (1 + 2 * m);
        if (!(fabs(c) + half < FLT_MAX)) return sf_error(ctx, SF_ERR_RANGE, "shape cube: the cube does not fit float32");
        out->lo[k] = (float)(c - half);
        out->hi[k] = (float)(c + half);
    }
    return SF_OK;
}

SFDEF sf_result sf_voxel_grid_alloc(sf_context *ctx, sf_voxel_grid *g, int res, const sf_cube *cube)
{
    sf_result r;
    memset(g, 0, sizeof *g);
    r = sf__check_cube(ctx, "voxel grid", res, cube);
    if (r != SF_OK) return r;
    g->occ = (unsigned char *)sf__calloc(ctx, (size_t)res * res * res, 1);
    if (!g->occ) return SF_ERR_NOMEM;
    g->res = res;
    g->cube = *cube;
    return SF_OK;
}

SFDEF void sf_voxel_grid_free(sf_voxel_grid *g)
{
    SF_FREE(g->occ);
    memset(g, 0, sizeof *g);
}

SFDEF size_t sf_voxel_count(const sf_voxel_grid *g)
{
    size_t i, n = (size_t)g->res * g->res * g->res, c = 0;
    for (i = 0; i < n; i++) c += g->occ[i] != 0;
    return c;
}

SFDEF void sf_voxel_grid_to_floats(const sf_voxel_grid *g, float *dst)
{
    size_t i, n = (size_t)g->res * g->res * g->res;
    for (i = 0; i < n; i++) dst[i] = g->occ[i] ? 1.0f : 0.0f;
}

/* Options with their defaults applied, and the cube. */
static sf_result sf__vox_setup(sf_context *ctx, const char *who, const float *points, int n,
                               const sf_voxelize_options *opts, sf_voxelize_options *o, sf_voxel_grid *out)
{
    sf_result r;
    memset(o, 0, sizeof *o);
    if (opts) *o = *opts;
    if (o->res == 0) o->res = 32;
    if (o->res < 1 || o->res > SF_VOXEL_MAX_RES)
        return sf_error(ctx, SF_ERR_RANGE, "%s: resolution %d outside [1, %d]", who, o->res, SF_VOXEL_MAX_RES);
    if (!o->use_cube) {
        r = sf_shape_cube(ctx, points, n, o->margin, &o->cube);
        if (r != SF_OK) return r;
    }
    return sf_voxel_grid_alloc(ctx, out, o->res, &o->cube);
}

/* The voxel of coordinate x on axis k, or -1 outside [lo, hi] (hi itself is in the last voxel). */
static int sf__voxel_index(const sf_voxel_grid *g, int k, float x)
{
    double s = ((double)x - g->cube.lo[k]) / ((double)g->cube.hi[k] - g->cube.lo[k]) * g->res;
    int a;
    if (!(s >= 0 && s <= g->res)) return -1;
    a = (int)s;
    return a < g->res ? a : g->res - 1;
}

SFDEF sf_result sf_voxelize_points(sf_context *ctx, const float *points, int n, const sf_voxelize_options *opts,
                                   sf_voxel_grid *out, int *n_outside)
{
    sf_voxelize_options o;
    int i, outside = 0;
    sf_result r = sf__check_points(ctx, "voxelize points", points, n);
    memset(out, 0, sizeof *out);
    if (n_outside) *n_outside = 0;
    if (r != SF_OK) return r;
    if ((r = sf__vox_setup(ctx, "voxelize points", points, n, opts, &o, out)) != SF_OK) return r;
    for (i = 0; i < n; i++) {
        const float *p = points + 3 * (size_t)i;
        int a = sf__voxel_index(out, 0, p[0]), b = sf__voxel_index(out, 1, p[1]), c = sf__voxel_index(out, 2, p[2]);
        if (a < 0 || b < 0 || c < 0) { outside++; continue; }
        out->occ[((size_t)a * o.res + b) * o.res + c] = 1;
    }
    if (n_outside) *n_outside = outside;
    if (o.fill) return sf_voxel_fill(ctx, out);
    return SF_OK;
}

/* Triangle / closed box overlap by the separating-axis theorem: the box's 3 face normals, the
   triangle's normal and the 9 cross products of their edges. v: corners relative to the box
   center; hs: the box's half sizes. */
static int sf__tri_box_overlap(const double v[3][3], const double e[3][3], const double nrm[3], const double hs[3])
{
    int i, k;
    double d = nrm[0] * v[0][0] + nrm[1] * v[0][1] + nrm[2] * v[0][2];
    double rad = hs[0] * fabs(nrm[0]) + hs[1] * fabs(nrm[1]) + hs[2] * fabs(nrm[2]);
    if (d > rad || d < -rad) return 0;
    for (k = 0; k < 3; k++) {
        double mn = v[0][k], mx = v[0][k];
        for (i = 1; i < 3; i++) { if (v[i][k] < mn) mn = v[i][k]; if (v[i][k] > mx) mx = v[i][k]; }
        if (mn > hs[k] || mx < -hs[k]) return 0;
    }
    for (i = 0; i < 3; i++)          /* edge i */
        for (k = 0; k < 3; k++) {    /* x unit axis k */
            int k1 = (k + 1) % 3, k2 = (k + 2) % 3, j;
            double a[3], mn, mx;
            a[k] = 0; a[k1] = -e[i][k2]; a[k2] = e[i][k1];    /* e_k x edge */
            mn = mx = a[k1] * v[0][k1] + a[k2] * v[0][k2];
            for (j = 1; j < 3; j++) {
                double q = a[k1] * v[j][k1] + a[k2] * v[j][k2];
                if (q < mn) mn = q;
                if (q > mx) mx = q;
            }
            rad = hs[k1] * fabs(a[k1]) + hs[k2] * fabs(a[k2]);
            if (mn > rad || mx < -rad) return 0;
        }
    return 1;
}

/* Voxelization runs in two passes: tasks over triangle ranges find each triangle's x voxel
   range, then tasks that own slabs of x planes test the triangles reaching their slab, so each
   voxel is written by one task only (and a set of voxels does not depend on the split). */
typedef struct sf__vox_job {
    const sf_mesh *m;
    sf_voxel_grid *g;
    int16_t *xr;                 /* (T, 2) first and last x voxel; first > last: outside */
    int n_tasks, pass;
} sf__vox_job;

static void sf__vox_xrange_task(const sf__vox_job *J, int task)
{
    const sf_mesh *m = J->m;
    int R = J->g->res, T = m->n_faces, f = (int)((int64_t)T * task / J->n_tasks), e = (int)((int64_t)T * (task + 1) / J->n_tasks);
    double lo = J->g->cube.lo[0], h = ((double)J->g->cube.hi[0] - J->g->cube.lo[0]) / R;
    for (; f < e; f++) {
        const int32_t *t = m->faces + 3 * (size_t)f;
        double a = ((double)m->positions[3 * (size_t)t[0]] - lo) / h, b = ((double)m->positions[3 * (size_t)t[1]] - lo) / h;
        double c = ((double)m->positions[3 * (size_t)t[2]] - lo) / h;
        double mn = a < b ? (a < c ? a : c) : (b < c ? b : c), mx = a > b ? (a > c ? a : c) : (b > c ? b : c);
        int b0, b1;
        if (mx < 0 || mn > R) { J->xr[2 * (size_t)f] = 1; J->xr[2 * (size_t)f + 1] = 0; continue; }
        /* clamped before the conversion: a huge triangle must not overflow the int */
        b0 = mn < 0 ? 0 : (int)ceil(mn) - 1;
        b1 = mx > R - 1 ? R - 1 : (int)floor(mx);
        J->xr[2 * (size_t)f] = (int16_t)(b0 < 0 ? 0 : b0);
        J->xr[2 * (size_t)f + 1] = (int16_t)b1;
    }
}

static void sf__vox_task(void *arg, int task)
{
    const sf__vox_job *J = (const sf__vox_job *)arg;
    const sf_mesh *m = J->m;
    sf_voxel_grid *g = J->g;
    int R = g->res, f, k;
    int x0 = R * task / J->n_tasks, x1 = R * (task + 1) / J->n_tasks;
    double lo[3], h[3], hs[3];
    if (J->pass == 0) { sf__vox_xrange_task(J, task); return; }
    for (k = 0; k < 3; k++) {
        lo[k] = g->cube.lo[k];
        h[k] = ((double)g->cube.hi[k] - g->cube.lo[k]) / R;
        hs[k] = 0.5 * h[k];
    }
    for (f = 0; f < m->n_faces; f++) {
        const int32_t *t = m->faces + 3 * (size_t)f;
        double p[3][3], e[3][3], nrm[3], v[3][3];
        int b0[3], b1[3], a, b, c, i, single = 1;
        if (J->xr[2 * (size_t)f + 1] < x0 || J->xr[2 * (size_t)f] >= x1 || J->xr[2 * (size_t)f] > J->xr[2 * (size_t)f + 1]) continue;
        for (i = 0; i < 3; i++)
            for (k = 0; k < 3; k++) p[i][k] = ((double)m->positions[3 * (size_t)t[i] + k] - lo[k]) / h[k];
        /* the candidate voxels: the closed boxes meeting the triangle's bounding box */
        for (k = 0; k < 3; k++) {
            double mn = p[0][k], mx = p[0][k];
            for (i = 1; i < 3; i++) { if (p[i][k] < mn) mn = p[i][k]; if (p[i][k] > mx) mx = p[i][k]; }
            if (mx < 0 || mn > R) break;
            /* clamped to [-1, R] before the conversion (a huge triangle must not overflow) */
            b0[k] = (int)ceil(mn < -1 ? -1 : mn) - 1;
            b1[k] = (int)floor(mx > R ? R : mx);
            single &= b0[k] == b1[k];   /* the bounding box lies in one closed voxel */
            if (b0[k] < 0) b0[k] = 0;
            if (b1[k] > R - 1) b1[k] = R - 1;
        }
        if (k < 3) continue;
        if (b0[0] < x0) b0[0] = x0;
        if (b1[0] > x1 - 1) b1[0] = x1 - 1;
        if (b0[0] > b1[0] || b0[1] > b1[1] || b0[2] > b1[2]) continue;
        if (single) {   /* inside one voxel: it overlaps, no test needed */
            g->occ[((size_t)b0[0] * R + b0[1]) * R + b0[2]] = 1;
            continue;
        }
        for (i = 0; i < 3; i++)
            for (k = 0; k < 3; k++) {
                p[i][k] = (double)m->positions[3 * (size_t)t[i] + k];
            }
        for (k = 0; k < 3; k++) { e[0][k] = p[1][k] - p[0][k]; e[1][k] = p[2][k] - p[1][k]; e[2][k] = p[0][k] - p[2][k]; }
        nrm[0] = e[0][1] * e[1][2] - e[0][2] * e[1][1];
        nrm[1] = e[0][2] * e[1][0] - e[0][0] * e[1][2];
        nrm[2] = e[0][0] * e[1][1] - e[0][1] * e[1][0];
        for (a = b0[0]; a <= b1[0]; a++)
            for (b = b0[1]; b <= b1[1]; b++)
                for (c = b0[2]; c <= b1[2]; c++) {
                    unsigned char *o = &g->occ[((size_t)a * R + b) * R + c];
                    double ctr[3];
                    if (*o) continue;
                    ctr[0] = lo[0] + (a + 0.5) * h[0];
                    ctr[1] = lo[1] + (b + 0.5) * h[1];
                    ctr[2] = lo[2] + (c + 0.5) * h[2];
                    for (i = 0; i < 3; i++)
                        for (k = 0; k < 3; k++) v[i][k] = p[i][k] - ctr[k];
                    if (sf__tri_box_overlap((const double(*)[3])v, (const double(*)[3])e, nrm, hs)) *o = 1;
                }
    }
}

SFDEF sf_result sf_voxelize_mesh(sf_context *ctx, const sf_mesh *m, const sf_voxelize_options *opts, sf_voxel_grid *out)
{
    sf_voxelize_options o;
    sf__vox_job J;
    sf_result r;
    memset(out, 0, sizeof *out);
    if (!m || m->n_vertices < 1) return sf_error(ctx, SF_ERR_INVALID, "voxelize: empty mesh");
    if ((r = sf_mesh_validate(ctx, m)) != SF_OK) return r;
    if (m->n_faces == 0) return sf_voxelize_points(ctx, m->positions, m->n_vertices, opts, out, NULL);
    if ((r = sf__vox_setup(ctx, "voxelize", m->positions, m->n_vertices, opts, &o, out)) != SF_OK) return r;
    J.m = m;
    J.g = out;
    /* the x ranges live in the context's scratch: no page faults when called again */
    J.xr = (int16_t *)sf__scratch(ctx, (size_t)m->n_faces + 1);
    if (!J.xr) { sf_voxel_grid_free(out); return SF_ERR_NOMEM; }
    J.n_tasks = ctx->parallel_for ? (o.res < 16 ? o.res : 16) : 1;
    J.pass = 0;
    sf_parallel_run(ctx, J.n_tasks, sf__vox_task, &J);
    J.pass = 1;
    sf_parallel_run(ctx, J.n_tasks, sf__vox_task, &J);
    if (o.fill) return sf_voxel_fill(ctx, out);
    return SF_OK;
}

SFDEF sf_result sf_voxel_fill(sf_context *ctx, sf_voxel_grid *g)
{
    int R = g->res;
    size_t n = (size_t)R * R * R, head = 0, tail = 0, i;
    int32_t *queue;
    unsigned char *occ = g->occ;
    if (!occ || R < 1) return sf_error(ctx, SF_ERR_INVALID, "voxel fill: empty grid");
    queue = (int32_t *)sf__scratch(ctx, n);   /* reused across calls: no page faults */
    if (!queue) return SF_ERR_NOMEM;
    /* 2 marks "outside": every empty border voxel, then whatever empty voxel they reach */
    for (i = 0; i < n; i++) {
        int a = (int)(i / ((size_t)R * R)), b = (int)(i / R % R), c = (int)(i % R);
        if (!occ[i] && (a == 0 || b == 0 || c == 0 || a == R - 1 || b == R - 1 || c == R - 1)) {
            occ[i] = 2;
            queue[tail++] = (int32_t)i;
        }
    }
    while (head < tail) {
        size_t v = (size_t)queue[head++];
        int a = (int)(v / ((size_t)R * R)), b = (int)(v / R % R), c = (int)(v % R), d;
        for (d = 0; d < 6; d++) {
            int na = a + (d == 0) - (d == 1), nb = b + (d == 2) - (d == 3), nc = c + (d == 4) - (d == 5);
            size_t u;
            if (na < 0 || nb < 0 || nc < 0 || na >= R || nb >= R || nc >= R) continue;
            u = ((size_t)na * R + nb) * R + nc;
            if (!occ[u]) { occ[u] = 2; queue[tail++] = (int32_t)u; }
        }
    }
    for (i = 0; i < n; i++) occ[i] = occ[i] != 2;
    return SF_OK;
}

/* --- binvox ----------------------------------------------------------------------------------- */
SFDEF sf_result sf_binvox_load_memory(sf_context *ctx, const void *data, size_t size, const char *name,
                                      sf_voxel_grid *out)
{
    const unsigned char *d = (const unsigned char *)data, *end = d + size;
    const unsigned char *p = d;
    double tr[3] = {0, 0, 0}, scale = 1;
    long long dims[3] = {0, 0, 0};
    int have_dim = 0, version = 1, line_no = 0, R, k;
    size_t n, pos = 0;
    sf_cube cube;
    sf_result r;
    char line[256];
    memset(out, 0, sizeof *out);
    if (!name) name = "binvox";
    if (!data) return sf_error(ctx, SF_ERR_INVALID, "%s: no data", name);
    for (;;) {
        size_t len = 0;
        const char *s, *e;
        line_no++;
        while (p < end && *p != '\n') {
            if (len + 1 >= sizeof line) return sf_error(ctx, SF_ERR_FORMAT, "%s: header line %d is too long", name, line_no);
            if (*p == 0) return sf_error(ctx, SF_ERR_FORMAT, "%s:%d: NUL byte in the header", name, line_no);
            line[len++] = (char)*p++;
        }
        if (p >= end) return sf_error(ctx, SF_ERR_FORMAT, "%s: header ends before \"data\"", name);
        p++;
        if (len && line[len - 1] == '\r') len--;
        line[len] = 0;
        s = line;
        if (line_no == 1) {
            if (strncmp(line, "#binvox ", 8) != 0) return sf_error(ctx, SF_ERR_FORMAT, "%s: not a binvox file (no \"#binvox\" line)", name);
            version = atoi(line + 8);
            if (version != 1 && version != 2) return sf_error(ctx, SF_ERR_UNSUPPORTED, "%s: binvox version %d", name, version);
            continue;
        }
        while (*s == ' ' || *s == '\t') s++;
        if (strcmp(s, "data") == 0) break;
        if (strncmp(s, "dim", 3) == 0 && (s[3] == ' ' || s[3] == '\t')) {
            for (s += 3, k = 0; k < 3; k++) {
                while (*s == ' ' || *s == '\t') s++;
                if (!sf__parse_long(s, &e, &dims[k])) return sf_error(ctx, SF_ERR_FORMAT, "%s:%d: bad dim", name, line_no);
                s = e;
            }
            have_dim = 1;
        } else if (strncmp(s, "translate", 9) == 0 && (s[9] == ' ' || s[9] == '\t')) {
            for (s += 9, k = 0; k < 3; k++) {
                while (*s == ' ' || *s == '\t') s++;
                if (!sf__parse_double(s, &e, &tr[k]) || !isfinite(tr[k])) return sf_error(ctx, SF_ERR_FORMAT, "%s:%d: bad translate", name, line_no);
                s = e;
            }
        } else if (strncmp(s, "scale", 5) == 0 && (s[5] == ' ' || s[5] == '\t')) {
            s += 5;
            while (*s == ' ' || *s == '\t') s++;
            if (!sf__parse_double(s, &e, &scale) || !isfinite(scale) || !(scale > 0))
                return sf_error(ctx, SF_ERR_FORMAT, "%s:%d: bad scale (must be positive)", name, line_no);
            s = e;
        } else if (*s) {
            return sf_error(ctx, SF_ERR_FORMAT, "%s:%d: unknown header line \"%.40s\"", name, line_no, s);
        }
        while (*s == ' ' || *s == '\t') s++;
        if (*s) return sf_error(ctx, SF_ERR_FORMAT, "%s:%d: trailing characters in the header", name, line_no);
    }
    if (!have_dim) return sf_error(ctx, SF_ERR_FORMAT, "%s: no \"dim\" line", name);
    if (dims[0] != dims[1] || dims[1] != dims[2]) return sf_error(ctx, SF_ERR_UNSUPPORTED, "%s: grid %lld x %lld x %lld is not cubic", name, dims[0], dims[1], dims[2]);
    if (dims[0] < 1 || dims[0] > SF_VOXEL_MAX_RES) return sf_error(ctx, SF_ERR_UNSUPPORTED, "%s: dim %lld outside [1, %d]", name, dims[0], SF_VOXEL_MAX_RES);
    R = (int)dims[0];
    for (k = 0; k < 3; k++)
        if (!(fabs(tr[k]) + scale < FLT_MAX)) return sf_error(ctx, SF_ERR_FORMAT, "%s: translate / scale outside float32", name);
    /* hi from the float lo, as a reload of what sf_binvox_save writes computes it: far from the
       origin a small scale can vanish in float32, and the cube must not be empty then either.
       The volatile keeps the rounding to float: GCC 12's vectorizer at -O2 folded
       (double)(float)t back into t here. */
    for (k = 0; k < 3; k++) {
        volatile float lo = (float)tr[k];
        cube.lo[k] = lo;
        cube.hi[k] = (float)((double)lo + scale);
    }
    for (k = 0; k < 3; k++)
        if (!(cube.hi[k] > cube.lo[k]) || !isfinite(cube.hi[k]))
            return sf_error(ctx, SF_ERR_FORMAT, "%s: translate / scale give an empty or infinite cube", name);
    if ((r = sf_voxel_grid_alloc(ctx, out, R, &cube)) != SF_OK) return r;
    n = (size_t)R * R * R;
    while (pos < n) {
        unsigned value, count;
        if (end - p < 2) { sf_voxel_grid_free(out); return sf_error(ctx, SF_ERR_FORMAT, "%s: voxel data ends after %lu of %lu voxels", name, (unsigned long)pos, (unsigned long)n); }
        value = p[0]; count = p[1]; p += 2;
        if (version == 1 && value > 1) { sf_voxel_grid_free(out); return sf_error(ctx, SF_ERR_FORMAT, "%s: value %u in a version 1 file (byte %ld)", name, value, (long)(p - d - 2)); }
        if (count > n - pos) { sf_voxel_grid_free(out); return sf_error(ctx, SF_ERR_FORMAT, "%s: a run goes past the last voxel", name); }
        if (value)
            for (; count; count--, pos++) {
                /* binvox: y fastest, then z, then x */
                size_t x = pos / ((size_t)R * R), z = pos / R % R, y = pos % R;
                out->occ[(x * R + y) * R + z] = 1;
            }
        else pos += count;
    }
    if (p != end) { sf_voxel_grid_free(out); return sf_error(ctx, SF_ERR_FORMAT, "%s: %ld bytes after the last voxel", name, (long)(end - p)); }
    return SF_OK;
}

SFDEF sf_result sf_binvox_save_to_func(sf_context *ctx, const sf_voxel_grid *g, sf_write_fn fn, void *user)
{
    sf__out *o;
    char head[256];
    int R = g->res, failed;
    size_t n, pos;
    unsigned char run[2] = {0, 0};
    sf_result r = sf__check_cube(ctx, "binvox", R, &g->cube);
    if (r != SF_OK) return r;
    if (!g->occ) return sf_error(ctx, SF_ERR_INVALID, "binvox: empty grid");
    if (!(o = (sf__out *)sf__alloc(ctx, 1, sizeof *o))) return SF_ERR_NOMEM;
    o->fn = fn; o->user = user; o->len = 0; o->failed = 0;
    snprintf(head, sizeof head, "#binvox 1\ndim %d %d %d\ntranslate ", R, R, R);
    sf__out_str(o, head);
    sf__out_float(o, g->cube.lo[0]); sf__out_str(o, " ");
    sf__out_float(o, g->cube.lo[1]); sf__out_str(o, " ");
    sf__out_float(o, g->cube.lo[2]); sf__out_str(o, "\nscale ");
    sf__out_float(o, g->cube.hi[0] - g->cube.lo[0]); sf__out_str(o, "\ndata\n");
    n = (size_t)R * R * R;
    for (pos = 0; pos < n; pos++) {
        size_t x = pos / ((size_t)R * R), z = pos / R % R, y = pos % R;
        unsigned char v = g->occ[(x * R + y) * R + z] != 0;
        if (run[1] && (v != run[0] || run[1] == 255)) { sf__out_bytes(o, run, 2); run[1] = 0; }
        run[0] = v;
        run[1]++;
    }
    if (run[1]) sf__out_bytes(o, run, 2);
    sf__out_flush(o);
    failed = o->failed;
    SF_FREE(o);
    return failed ? sf_error(ctx, SF_ERR_IO, "binvox: write failed") : SF_OK;
}

#ifndef SF_NO_STDIO
SFDEF sf_result sf_binvox_load(sf_context *ctx, const char *path, sf_voxel_grid *out)
{
    unsigned char *buf;
    size_t size;
    sf_result r = sf_read_file(ctx, path, &buf, &size);
    memset(out, 0, sizeof *out);
    if (r != SF_OK) return r;
    r = sf_binvox_load_memory(ctx, buf, size, path, out);
    SF_FREE(buf);
    return r;
}
static sf_result sf__produce_binvox(sf_context *ctx, sf_write_fn fn, void *fn_user, void *user)
{
    return sf_binvox_save_to_func(ctx, (const sf_voxel_grid *)user, fn, fn_user);
}
SFDEF sf_result sf_binvox_save(sf_context *ctx, const char *path, const sf_voxel_grid *g)
{
    return sf_write_file_atomic(ctx, path, sf__produce_binvox, (void *)(uintptr_t)g);
}
#endif

/* --- free-form deformation -------------------------------------------------------------------- */
SFDEF const char *sf_ffd_basis_name(sf_ffd_basis b) { return b == SF_FFD_BERNSTEIN ? "bernstein" : "bspline"; }

SFDEF int sf_ffd_basis_from_name(const char *name)
{
    if (!name) return -1;
    if (strcmp(name, "bspline") == 0) return SF_FFD_BSPLINE;
    if (strcmp(name, "bernstein") == 0) return SF_FFD_BERNSTEIN;
    return -1;
}

SFDEF void sf_ffd_basis_weights(sf_ffd_basis b, float u, float w[4])
{
    if (b == SF_FFD_BERNSTEIN) {
        float t = (1.0f + u) * (1.0f / 3.0f), s = 1.0f - t;
        w[0] = s * s * s;
        w[1] = 3.0f * t * s * s;
        w[2] = 3.0f * t * t * s;
        w[3] = t * t * t;
    } else {
        float u2 = u * u, u3 = u2 * u, s = 1.0f - u;
        w[0] = s * s * s * (1.0f / 6.0f);
        w[1] = (3.0f * u3 - 6.0f * u2 + 4.0f) * (1.0f / 6.0f);
        w[2] = (-3.0f * u3 + 3.0f * u2 + 3.0f * u + 1.0f) * (1.0f / 6.0f);
        w[3] = u3 * (1.0f / 6.0f);
    }
}

SFDEF sf_result sf_flow_field_alloc(sf_context *ctx, sf_flow_field *f, int res, const sf_cube *cube, sf_ffd_basis basis)
{
    sf_result r;
    memset(f, 0, sizeof *f);
    if ((r = sf__check_cube(ctx, "flow field", res, cube)) != SF_OK) return r;
    if (basis != SF_FFD_BSPLINE && basis != SF_FFD_BERNSTEIN) return sf_error(ctx, SF_ERR_INVALID, "flow field: unknown basis %d", (int)basis);
    f->v = (float *)sf__calloc(ctx, (size_t)res * res * res * 3, sizeof(float));
    if (!f->v) return SF_ERR_NOMEM;
    f->res = res;
    f->cube = *cube;
    f->basis = basis;
    return SF_OK;
}

SFDEF void sf_flow_field_free(sf_flow_field *f)
{
    SF_FREE(f->v);
    memset(f, 0, sizeof *f);
}

SFDEF void sf_flow_field_from_channels(sf_flow_field *f, const float *chw)
{
    size_t i, n = (size_t)f->res * f->res * f->res;
    int c;
    for (c = 0; c < 3; c++)
        for (i = 0; i < n; i++) f->v[3 * i + c] = chw[c * n + i];
}

SFDEF void sf_flow_field_to_channels(const sf_flow_field *f, float *chw)
{
    size_t i, n = (size_t)f->res * f->res * f->res;
    int c;
    for (c = 0; c < 3; c++)
        for (i = 0; i < n; i++) chw[c * n + i] = f->v[3 * i + c];
}

/* The stencil of coordinate x on axis k: first vertex a0 - 1 and the 4 weights. s is clamped to
   a range where all 4 vertices are ghosts anyway, so far points cannot overflow the index. */
static int sf__ffd_axis(const sf_flow_field *f, int k, float x, float w[4])
{
    double s = ((double)x - f->cube.lo[k]) / ((double)f->cube.hi[k] - f->cube.lo[k]) * f->res - 0.5, a0;
    if (!(s > -4.0)) s = -4.0;           /* NaN lands here too: all ghosts */
    if (s > f->res + 3.0) s = f->res + 3.0;
    a0 = floor(s);
    sf_ffd_basis_weights(f->basis, (float)(s - a0), w);
    return (int)a0 - 1;
}

SFDEF int sf_ffd_weights(const sf_flow_field *f, const float p[3], int32_t idx[64], float w[64])
{
    float wx[4], wy[4], wz[4];
    int a = sf__ffd_axis(f, 0, p[0], wx), b = sf__ffd_axis(f, 1, p[1], wy), c = sf__ffd_axis(f, 2, p[2], wz);
    int R = f->res, i, j, k, n = 0;
    for (i = 0; i < 4; i++)
        for (j = 0; j < 4; j++)
            for (k = 0; k < 4; k++) {
                int q = (i * 4 + j) * 4 + k, x = a + i, y = b + j, z = c + k;
                int in = x >= 0 && y >= 0 && z >= 0 && x < R && y < R && z < R;
                idx[q] = in ? (int32_t)(((size_t)x * R + y) * R + z) : -1;
                w[q] = wx[i] * wy[j] * wz[k];
                n += in;
            }
    return n;
}

/* Displacement of one point: the 4 x 4 x 4 stencil as 16 runs of 4 consecutive z vertices. */
static void sf__ffd_displace(const sf_flow_field *f, const float *p, float d[3])
{
    float wx[4], wy[4], wz[4];
    int a = sf__ffd_axis(f, 0, p[0], wx), b = sf__ffd_axis(f, 1, p[1], wy), c = sf__ffd_axis(f, 2, p[2], wz);
    int R = f->res, i, j, k;
    float dx = 0, dy = 0, dz = 0;
    if (a >= 0 && b >= 0 && c >= 0 && a + 3 < R && b + 3 < R && c + 3 < R) {
        for (i = 0; i < 4; i++)
            for (j = 0; j < 4; j++) {
                const float *v = f->v + 3 * (((size_t)(a + i) * R + (b + j)) * R + c);
                float w = wx[i] * wy[j];
                float sx = wz[0] * v[0] + wz[1] * v[3] + wz[2] * v[6] + wz[3] * v[9];
                float sy = wz[0] * v[1] + wz[1] * v[4] + wz[2] * v[7] + wz[3] * v[10];
                float sz = wz[0] * v[2] + wz[1] * v[5] + wz[2] * v[8] + wz[3] * v[11];
                dx += w * sx; dy += w * sy; dz += w * sz;
            }
    } else {
        for (i = 0; i < 4; i++) {
            if (a + i < 0 || a + i >= R) continue;
            for (j = 0; j < 4; j++) {
                float w = wx[i] * wy[j];
                if (b + j < 0 || b + j >= R) continue;
                for (k = 0; k < 4; k++) {
                    const float *v;
                    if (c + k < 0 || c + k >= R) continue;
                    v = f->v + 3 * (((size_t)(a + i) * R + (b + j)) * R + (c + k));
                    dx += w * wz[k] * v[0]; dy += w * wz[k] * v[1]; dz += w * wz[k] * v[2];
                }
            }
        }
    }
    d[0] = dx; d[1] = dy; d[2] = dz;
}

typedef struct sf__ffd_job { const sf_flow_field *f; const float *in; float *out; int n, n_tasks; } sf__ffd_job;

static void sf__ffd_task(void *arg, int task)
{
    const sf__ffd_job *J = (const sf__ffd_job *)arg;
    int i = (int)((int64_t)J->n * task / J->n_tasks), e = (int)((int64_t)J->n * (task + 1) / J->n_tasks);
    for (; i < e; i++) {
        const float *p = J->in + 3 * (size_t)i;
        float d[3], *o = J->out + 3 * (size_t)i;
        sf__ffd_displace(J->f, p, d);
        o[0] = p[0] + d[0]; o[1] = p[1] + d[1]; o[2] = p[2] + d[2];
    }
}

static sf_result sf__check_flow(sf_context *ctx, const char *who, const sf_flow_field *f, int need_v)
{
    sf_result r = sf__check_cube(ctx, who, f->res, &f->cube);
    if (r != SF_OK) return r;
    if (f->basis != SF_FFD_BSPLINE && f->basis != SF_FFD_BERNSTEIN) return sf_error(ctx, SF_ERR_INVALID, "%s: unknown basis %d", who, (int)f->basis);
    if (need_v && !f->v) return sf_error(ctx, SF_ERR_INVALID, "%s: the flow has no values", who);
    return SF_OK;
}

SFDEF sf_result sf_ffd_apply(sf_context *ctx, const sf_flow_field *f, const float *points, int n, float *out)
{
    sf__ffd_job J;
    sf_result r = sf__check_flow(ctx, "ffd", f, 1);
    if (r != SF_OK) return r;
    if ((r = sf__check_points(ctx, "ffd", points, n)) != SF_OK) return r;
    if (n > 0 && !out) return sf_error(ctx, SF_ERR_INVALID, "ffd: no output");
    J.f = f; J.in = points; J.out = out; J.n = n;
    J.n_tasks = ctx->parallel_for && n >= 8192 ? 32 : 1;
    sf_parallel_run(ctx, J.n_tasks, sf__ffd_task, &J);
    return SF_OK;
}

SFDEF sf_result sf_ffd_apply_mesh(sf_context *ctx, const sf_flow_field *f, sf_mesh *m)
{
    sf_result r = sf_ffd_apply(ctx, f, m->positions, m->n_vertices, m->positions);
    if (r == SF_OK && m->normals && m->n_faces > 0) r = sf_mesh_compute_normals(ctx, m);
    return r;
}

/* --- flow fitting ----------------------------------------------------------------------------- */
/* The normal equations are applied without forming W: W x gathers each point's 4 x 4 x 4 stencil
   (16 runs of 4 consecutive z vertices, as in sf_ffd_apply) and W'y splats it back. Points are
   kept sorted by their stencil's first x plane, so a splat task that owns a slab of x planes
   visits only the points reaching it, always in the same order: the sums are the same for any
   number of threads. */
typedef struct sf__fitpt { int32_t a, b, c; float wx[4], wy[4], wz[4]; } sf__fitpt;

typedef struct sf__fit {
    const sf__fitpt *pt;         /* (n) sorted by a */
    const int32_t *aoff;         /* (R + 9) first point of each a + 5 */
    int n, R, n_tasks, n_slabs;  /* point tasks (W x), lattice slabs (W'y) */
    int mode;                    /* 0: y = W x; 1: y = W'yp; 2: y = diag(W'W) */
    const double *x, *yp;
    double *y;
} sf__fit;

static void sf__fit_gather(const sf__fit *F, int i, double out[3])
{
    const sf__fitpt *q = &F->pt[i];
    int R = F->R, ii, jj, kk;
    double s0 = 0, s1 = 0, s2 = 0;
    if (q->a >= 0 && q->b >= 0 && q->c >= 0 && q->a + 3 < R && q->b + 3 < R && q->c + 3 < R) {
        for (ii = 0; ii < 4; ii++)
            for (jj = 0; jj < 4; jj++) {
                const double *v = F->x + 3 * (((size_t)(q->a + ii) * R + (q->b + jj)) * R + q->c);
                double w = (double)q->wx[ii] * q->wy[jj], z0 = q->wz[0], z1 = q->wz[1], z2 = q->wz[2], z3 = q->wz[3];
                s0 += w * (z0 * v[0] + z1 * v[3] + z2 * v[6] + z3 * v[9]);
                s1 += w * (z0 * v[1] + z1 * v[4] + z2 * v[7] + z3 * v[10]);
                s2 += w * (z0 * v[2] + z1 * v[5] + z2 * v[8] + z3 * v[11]);
            }
    } else {
        for (ii = 0; ii < 4; ii++)
            for (jj = 0; jj < 4; jj++)
                for (kk = 0; kk < 4; kk++) {
                    int x = q->a + ii, y = q->b + jj, z = q->c + kk;
                    const double *v;
                    double w;
                    if (x < 0 || y < 0 || z < 0 || x >= R || y >= R || z >= R) continue;
                    v = F->x + 3 * (((size_t)x * R + y) * R + z);
                    w = (double)q->wx[ii] * q->wy[jj] * q->wz[kk];
                    s0 += w * v[0]; s1 += w * v[1]; s2 += w * v[2];
                }
    }
    out[0] = s0; out[1] = s1; out[2] = s2;
}

static void sf__fit_task(void *arg, int task)
{
    const sf__fit *F = (const sf__fit *)arg;
    int R = F->R, i;
    if (F->mode == 0) {
        int e = (int)((int64_t)F->n * (task + 1) / F->n_tasks);
        for (i = (int)((int64_t)F->n * task / F->n_tasks); i < e; i++) sf__fit_gather(F, i, F->y + 3 * (size_t)i);
    } else {
        /* this task owns lattice planes [x0, x1) and the points whose stencil reaches them */
        int x0 = R * task / F->n_slabs, x1 = R * (task + 1) / F->n_slabs, lo = x0 - 3 + 5, hi = x1 - 1 + 5 + 1;
        size_t plane = (size_t)R * R * 3;
        double *y = F->y;
        if (lo < 0) lo = 0;
        if (hi > R + 8) hi = R + 8;
        memset(y + x0 * plane, 0, sizeof(double) * (size_t)(x1 - x0) * plane);
        for (i = F->aoff[lo]; i < F->aoff[hi]; i++) {
            const sf__fitpt *q = &F->pt[i];
            double d[3] = {0, 0, 0};
            int ii, jj, kk;
            if (F->mode == 1) { d[0] = F->yp[3 * (size_t)i]; d[1] = F->yp[3 * (size_t)i + 1]; d[2] = F->yp[3 * (size_t)i + 2]; }
            for (ii = 0; ii < 4; ii++) {
                int x = q->a + ii;
                if (x < x0 || x >= x1) continue;
                for (jj = 0; jj < 4; jj++) {
                    int yy = q->b + jj;
                    double wxy = (double)q->wx[ii] * q->wy[jj];
                    if (yy < 0 || yy >= R) continue;
                    for (kk = 0; kk < 4; kk++) {
                        int z = q->c + kk;
                        double w = wxy * q->wz[kk], *o;
                        if (z < 0 || z >= R) continue;
                        o = y + 3 * (((size_t)x * R + yy) * R + z);
                        if (F->mode == 1) { o[0] += w * d[0]; o[1] += w * d[1]; o[2] += w * d[2]; }
                        else o[0] += w * w;
                    }
                }
            }
        }
    }
}

static void sf__fit_run(sf_context *ctx, sf__fit *F, int mode, const double *x, const double *yp, double *y)
{
    F->n_slabs = F->n_tasks == 1 ? 1 : F->R < 16 ? F->R : 16;
    F->mode = mode;
    F->x = x; F->yp = yp; F->y = y;
    sf_parallel_run(ctx, mode == 0 ? F->n_tasks : F->n_slabs, sf__fit_task, F);
}

/* y += lambda x + mu L x over the touched vertices (act; active[3 i] > 0 marks them), L the graph
   Laplacian of their 6-neighbor pairs: (L x)_i = sum over touched neighbors j of (x_i - x_j) */
static void sf__fit_add_smooth(int R, const double *active, const int32_t *act, int nact, double lambda, double mu,
                               const double *x, double *y)
{
    int t, k;
    for (t = 0; t < nact; t++) {
        size_t i = (size_t)act[t], j;
        int a = (int)(i / ((size_t)R * R)), b = (int)(i / (size_t)R % (size_t)R), c = (int)(i % (size_t)R), d;
        for (k = 0; k < 3; k++) y[3 * i + k] += lambda * x[3 * i + k];
        if (mu == 0) continue;
        for (d = 0; d < 6; d++) {
            int na = a + (d == 0) - (d == 1), nb = b + (d == 2) - (d == 3), nc = c + (d == 4) - (d == 5);
            if (na < 0 || na >= R || nb < 0 || nb >= R || nc < 0 || nc >= R) continue;
            j = ((size_t)na * R + nb) * R + nc;
            if (!(active[3 * j] > 0)) continue;
            for (k = 0; k < 3; k++) y[3 * i + k] += mu * (x[3 * i + k] - x[3 * j + k]);
        }
    }
}

/* The conjugate gradients touch only the vertices some point touches (act, ascending): every
   other entry of their vectors stays exactly zero, so sums over act equal sums over the whole
   lattice to the bit, at a fraction of the cost (about 5% of the vertices at 64^3). */
static double sf__dot_act(const double *a, const double *b, const int32_t *act, int nact)
{
    double s = 0;
    int t, k;
    for (t = 0; t < nact; t++) {
        size_t i = 3 * (size_t)act[t];
        for (k = 0; k < 3; k++) s += a[i + k] * b[i + k];
    }
    return s;
}

SFDEF sf_result sf_ffd_fit(sf_context *ctx, sf_flow_field *f, const float *src, const float *dst, int n,
                           const sf_ffd_fit_options *opts, sf_ffd_fit_report *rep)
{
    sf_ffd_fit_options o;
    sf_ffd_fit_report z;
    sf__fit F;
    sf__fitpt *pt = NULL;
    int32_t *aoff = NULL, *order = NULL;
    double *work = NULL, *b, *x, *r, *zv, *p, *ap, *tmp, *diag, *d, rz, bnorm, dsum = 0, mu, lambda;
    int32_t *act;
    size_t nv, m3, i;
    int it, nact = 0, R;
    sf_result res;
    if (!rep) rep = &z;
    memset(rep, 0, sizeof *rep);
    memset(&o, 0, sizeof o);
    if (opts) o = *opts;
    if (o.damping == 0) o.damping = 1e-4;
    if (o.damping < 0) o.damping = 0;
    if (!(o.smoothness >= 0 && o.smoothness < 1e6)) return sf_error(ctx, SF_ERR_RANGE, "ffd fit: smoothness %g (0 .. 1e6)", o.smoothness);
    if (o.max_iterations <= 0) o.max_iterations = 2000;
    if (o.tolerance <= 0) o.tolerance = 1e-4;
    if ((res = sf__check_flow(ctx, "ffd fit", f, 0)) != SF_OK) return res;
    if ((res = sf__check_points(ctx, "ffd fit (source)", src, n)) != SF_OK) return res;
    if ((res = sf__check_points(ctx, "ffd fit (target)", dst, n)) != SF_OK) return res;
    if (n < 1) return sf_error(ctx, SF_ERR_INVALID, "ffd fit: no point pairs");
    if (n > (1 << 26)) return sf_error(ctx, SF_ERR_RANGE, "ffd fit: %d point pairs (at most 2^26)", n);
    R = f->res;
    nv = (size_t)R * R * R;
    m3 = 3 * nv;
    if (!f->v && !(f->v = (float *)sf__alloc(ctx, m3, sizeof(float)))) return SF_ERR_NOMEM;
    /* all work space in the context's scratch, reused by the next fit: no page faults then */
    work = (double *)sf__scratch(ctx, 2 * (7 * m3 + 6 * (size_t)n) + (sizeof(sf__fitpt) / 4 + 1) * (size_t)n + 2 * (size_t)R + 24 + nv);
    if (!work) { res = SF_ERR_NOMEM; goto done; }
    pt = (sf__fitpt *)(work + 7 * m3 + 6 * (size_t)n);
    order = (int32_t *)(pt + n);
    aoff = order + n;
    act = aoff + 2 * (size_t)R + 24;
    memset(aoff, 0, sizeof(int32_t) * ((size_t)R + 10));
    b = work; x = b + m3; r = x + m3; zv = r + m3; p = zv + m3; ap = p + m3; diag = ap + m3; tmp = diag + m3; d = tmp + 3 * (size_t)n;
    /* the stencils, counting-sorted by their first x plane (a in [-5, R + 2]) */
    for (i = 0; i < (size_t)n; i++) {
        sf__fitpt q;
        q.a = sf__ffd_axis(f, 0, src[3 * i], q.wx);
        aoff[q.a + 5 + 1]++;
    }
    for (i = 0; i < (size_t)R + 8; i++) aoff[i + 1] += aoff[i];
    {
        int32_t *fill = aoff + R + 10;
        memcpy(fill, aoff, sizeof(int32_t) * ((size_t)R + 9));
        for (i = 0; i < (size_t)n; i++) {
            sf__fitpt *q;
            float wx[4];
            int32_t a = sf__ffd_axis(f, 0, src[3 * i], wx), s = fill[a + 5]++;
            q = &pt[s];
            order[s] = (int32_t)i;
            q->a = a;
            memcpy(q->wx, wx, sizeof wx);
            q->b = sf__ffd_axis(f, 1, src[3 * i + 1], q->wy);
            q->c = sf__ffd_axis(f, 2, src[3 * i + 2], q->wz);
        }
    }
    F.pt = pt; F.aoff = aoff; F.n = n; F.R = R;
    F.n_tasks = ctx->parallel_for && n >= 4096 ? 16 : 1;
    /* diagonal of W'W; lambda relative to its mean over the active vertices */
    sf__fit_run(ctx, &F, 2, NULL, NULL, diag);
    for (i = 0; i < nv; i++)
        if (diag[3 * i] > 0) { act[nact++] = (int32_t)i; dsum += diag[3 * i]; }
    rep->n_active = nact;
    lambda = nact ? o.damping * dsum / nact : 0;   /* added with the smoothness over act, not in the splat */
    mu = nact && o.smoothness > 0 ? o.smoothness * dsum / nact : 0;
    /* b = W'(p' - p) */
    for (i = 0; i < (size_t)n; i++) {
        size_t s = (size_t)order[i];
        int k;
        for (k = 0; k < 3; k++) d[3 * i + k] = (double)dst[3 * s + k] - src[3 * s + k];
        rep->rms_target += d[3 * i] * d[3 * i] + d[3 * i + 1] * d[3 * i + 1] + d[3 * i + 2] * d[3 * i + 2];
    }
    rep->rms_target = sqrt(rep->rms_target / n);
    sf__fit_run(ctx, &F, 1, NULL, d, b);
    for (i = 0; i < nv; i++) {
        double deg = 0, w;
        if (mu > 0 && diag[3 * i] > 0) {       /* touched 6-neighbors: the Laplacian's diagonal */
            int a = (int)(i / ((size_t)R * R)), bq = (int)(i / (size_t)R % (size_t)R), c = (int)(i % (size_t)R), dd;
            for (dd = 0; dd < 6; dd++) {
                int na = a + (dd == 0) - (dd == 1), nb = bq + (dd == 2) - (dd == 3), nc = c + (dd == 4) - (dd == 5);
                if (na >= 0 && na < R && nb >= 0 && nb < R && nc >= 0 && nc < R && diag[3 * (((size_t)na * R + nb) * R + nc)] > 0) deg += 1;
            }
        }
        /* the Jacobi preconditioner, in place: it stays > 0 exactly where a point touches, which
           is all the neighbors' test above and sf__fit_add_smooth need */
        w = diag[3 * i] > 0 ? 1.0 / (diag[3 * i] + lambda + mu * deg) : 0;
        diag[3 * i] = diag[3 * i + 1] = diag[3 * i + 2] = w;
    }
    /* start from the weighted average of the displacements around each vertex, W'd / W'1 (close
       for smooth flows), then preconditioned conjugate gradients */
    for (i = 0; i < 3 * (size_t)n; i++) tmp[i] = 1;
    sf__fit_run(ctx, &F, 1, NULL, tmp, ap);
    for (i = 0; i < m3; i++) x[i] = ap[i] > 0 && diag[i] > 0 ? b[i] / ap[i] : 0;
    sf__fit_run(ctx, &F, 0, x, NULL, tmp);
    sf__fit_run(ctx, &F, 1, x, tmp, ap);
    sf__fit_add_smooth(R, diag, act, nact, lambda, mu, x, ap);
    for (i = 0; i < m3; i++) r[i] = b[i] - ap[i];
    for (i = 0; i < m3; i++) zv[i] = diag[i] * r[i];
    memcpy(p, zv, sizeof(double) * m3);
    rz = sf__dot_act(r, zv, act, nact);
    bnorm = sqrt(sf__dot_act(b, b, act, nact));
    rep->converged = bnorm == 0;
    for (it = 0; it < o.max_iterations && !rep->converged; it++) {
        double pap, alpha, rz1, beta;
        int t, k;
        sf__fit_run(ctx, &F, 0, p, NULL, tmp);
        sf__fit_run(ctx, &F, 1, p, tmp, ap);
        sf__fit_add_smooth(R, diag, act, nact, lambda, mu, p, ap);
        pap = sf__dot_act(p, ap, act, nact);
        if (!(pap > 0)) break;
        alpha = rz / pap;
        for (t = 0; t < nact; t++)
            for (k = 0; k < 3; k++) { size_t q = 3 * (size_t)act[t] + k; x[q] += alpha * p[q]; r[q] -= alpha * ap[q]; }
        rep->iterations = it + 1;
        if (sqrt(sf__dot_act(r, r, act, nact)) <= o.tolerance * bnorm) { rep->converged = 1; break; }
        for (t = 0; t < nact; t++)
            for (k = 0; k < 3; k++) { size_t q = 3 * (size_t)act[t] + k; zv[q] = diag[q] * r[q]; }
        rz1 = sf__dot_act(r, zv, act, nact);
        beta = rz1 / rz;
        rz = rz1;
        for (t = 0; t < nact; t++)
            for (k = 0; k < 3; k++) { size_t q = 3 * (size_t)act[t] + k; p[q] = zv[q] + beta * p[q]; }
    }
    for (i = 0; i < m3; i++)
        if (!(fabs(x[i]) < FLT_MAX)) { res = sf_error(ctx, SF_ERR_RANGE, "ffd fit: the solution left float32 (add damping)"); goto done; }
    for (i = 0; i < m3; i++) f->v[i] = diag[i] > 0 ? (float)x[i] : 0.0f;   /* untouched vertices: exactly 0 */
    /* the fit's residual at the points, with the float flow as it will be applied */
    for (i = 0; i < (size_t)n; i++) {
        float dd[3];
        double e2 = 0;
        int k;
        sf__ffd_displace(f, src + 3 * i, dd);
        for (k = 0; k < 3; k++) {
            double e = (double)src[3 * i + k] + dd[k] - dst[3 * i + k];
            e2 += e * e;
        }
        rep->rms_residual += e2;
        if (sqrt(e2) > rep->max_residual) rep->max_residual = sqrt(e2);
    }
    rep->rms_residual = sqrt(rep->rms_residual / n);
    res = SF_OK;
done:
    return res;
}

/* --- flow files ------------------------------------------------------------------------------- */
static int sf__parse_vec3(const char *s, float v[3])
{
    int k;
    for (k = 0; k < 3; k++) {
        const char *e;
        double d;
        while (*s == ' ') s++;
        if (!sf__parse_double(s, &e, &d) || !(fabs(d) <= FLT_MAX)) return 0;
        v[k] = (float)d;
        s = e;
        while (*s == ' ') s++;
        if (k < 2) { if (*s != ',') return 0; s++; }
    }
    return *s == 0;
}

SFDEF sf_result sf_flow_field_load_memory(sf_context *ctx, const void *data, size_t size, const char *name,
                                          sf_flow_field *out)
{
    sf_safetensors st;
    const sf_st_tensor *t;
    const char *lo, *hi, *basis;
    sf_cube cube;
    int R, bs = SF_FFD_BSPLINE;
    sf_result r;
    memset(out, 0, sizeof *out);
    if (!name) name = "flow";
    if ((r = sf_safetensors_parse(ctx, data, size, &st)) != SF_OK) return r;
    t = sf_safetensors_find(&st, "flow");
    lo = sf_safetensors_meta(&st, "lo");
    hi = sf_safetensors_meta(&st, "hi");
    basis = sf_safetensors_meta(&st, "basis");
    if (!t) { r = sf_error(ctx, SF_ERR_FORMAT, "%s: no tensor named \"flow\"", name); goto done; }
    if (t->ndim != 4 || t->shape[3] != 3 || t->shape[0] != t->shape[1] || t->shape[1] != t->shape[2] ||
        t->shape[0] < 1 || t->shape[0] > SF_VOXEL_MAX_RES) {
        r = sf_error(ctx, SF_ERR_SHAPE, "%s: \"flow\" must be (R, R, R, 3) with R in [1, %d]", name, SF_VOXEL_MAX_RES);
        goto done;
    }
    if (!lo || !hi || !sf__parse_vec3(lo, cube.lo) || !sf__parse_vec3(hi, cube.hi)) {
        r = sf_error(ctx, SF_ERR_FORMAT, "%s: metadata \"lo\" and \"hi\" must be \"x,y,z\"", name);
        goto done;
    }
    if (basis && (bs = sf_ffd_basis_from_name(basis)) < 0) {
        r = sf_error(ctx, SF_ERR_FORMAT, "%s: unknown basis \"%.40s\" (bspline, bernstein)", name, basis);
        goto done;
    }
    R = (int)t->shape[0];
    if ((r = sf_flow_field_alloc(ctx, out, R, &cube, (sf_ffd_basis)bs)) != SF_OK) goto done;
    if ((r = sf_safetensors_read_f32(ctx, t, out->v, (size_t)R * R * R * 3)) != SF_OK) { sf_flow_field_free(out); goto done; }
    {
        size_t i, n = (size_t)R * R * R * 3;
        for (i = 0; i < n; i++)
            if (!isfinite(out->v[i])) { sf_flow_field_free(out); r = sf_error(ctx, SF_ERR_FORMAT, "%s: the flow has a value that is not finite", name); goto done; }
    }
done:
    sf_safetensors_free(&st);
    return r;
}

SFDEF sf_result sf_flow_field_save_to_func(sf_context *ctx, const sf_flow_field *f, sf_write_fn fn, void *user)
{
    char lo[96], hi[96], b[3][32];
    const char *meta[6];
    int shape[4], k;
    sf_st_write_item item;
    sf_result r = sf__check_flow(ctx, "flow save", f, 1);
    if (r != SF_OK) return r;
    for (k = 0; k < 3; k++) sf__format_float(b[k], sizeof b[k], f->cube.lo[k]);
    snprintf(lo, sizeof lo, "%s,%s,%s", b[0], b[1], b[2]);
    for (k = 0; k < 3; k++) sf__format_float(b[k], sizeof b[k], f->cube.hi[k]);
    snprintf(hi, sizeof hi, "%s,%s,%s", b[0], b[1], b[2]);
    meta[0] = "lo"; meta[1] = lo; meta[2] = "hi"; meta[3] = hi; meta[4] = "basis"; meta[5] = sf_ffd_basis_name(f->basis);
    shape[0] = shape[1] = shape[2] = f->res; shape[3] = 3;
    item.name = "flow"; item.data = f->v; item.ndim = 4; item.shape = shape;
    return sf_safetensors_write_to_func(ctx, fn, user, &item, 1, meta, 3);
}

#ifndef SF_NO_STDIO
SFDEF sf_result sf_flow_field_load(sf_context *ctx, const char *path, sf_flow_field *out)
{
    unsigned char *buf;
    size_t size;
    sf_result r = sf_read_file(ctx, path, &buf, &size);
    memset(out, 0, sizeof *out);
    if (r != SF_OK) return r;
    r = sf_flow_field_load_memory(ctx, buf, size, path, out);
    SF_FREE(buf);
    return r;
}
static sf_result sf__produce_flow(sf_context *ctx, sf_write_fn fn, void *fn_user, void *user)
{
    return sf_flow_field_save_to_func(ctx, (const sf_flow_field *)user, fn, fn_user);
}
SFDEF sf_result sf_flow_field_save(sf_context *ctx, const char *path, const sf_flow_field *f)
{
    return sf_write_file_atomic(ctx, path, sf__produce_flow, (void *)(uintptr_t)f);
}
#endif

/* --- Sederberg-Parry lattices ----------------------------------------------------------------- */
static void sf__bernstein(int deg, double t, double *w)
{
    int i, j;
    double binom = 1;
    for (i = 0; i <= deg; i++) {
        double v = binom;
        for (j = 0; j < i; j++) v *= t;
        for (j = 0; j < deg - i; j++) v *= 1 - t;
        w[i] = v;
        binom = binom * (deg - i) / (i + 1);
    }
}

/* Inverse of the matrix with columns S, T, U; 0 if they are (nearly) dependent. */
static int sf__sp_inverse(const sf_sp_lattice *lat, double inv[3][3])
{
    const float (*a)[3] = lat->axes;
    double m[3][3], det;
    int i, j;
    for (i = 0; i < 3; i++) for (j = 0; j < 3; j++) m[i][j] = a[j][i];   /* column j = axis j */
    det = m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1]) - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0]) +
          m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0]);
    {
        double s0 = 0, s1 = 0, s2 = 0;
        for (i = 0; i < 3; i++) { s0 += m[i][0] * m[i][0]; s1 += m[i][1] * m[i][1]; s2 += m[i][2] * m[i][2]; }
        if (!isfinite(det) || fabs(det) <= 1e-12 * sqrt(s0 * s1 * s2)) return 0;
    }
    inv[0][0] = (m[1][1] * m[2][2] - m[1][2] * m[2][1]) / det;
    inv[0][1] = (m[0][2] * m[2][1] - m[0][1] * m[2][2]) / det;
    inv[0][2] = (m[0][1] * m[1][2] - m[0][2] * m[1][1]) / det;
    inv[1][0] = (m[1][2] * m[2][0] - m[1][0] * m[2][2]) / det;
    inv[1][1] = (m[0][0] * m[2][2] - m[0][2] * m[2][0]) / det;
    inv[1][2] = (m[0][2] * m[1][0] - m[0][0] * m[1][2]) / det;
    inv[2][0] = (m[1][0] * m[2][1] - m[1][1] * m[2][0]) / det;
    inv[2][1] = (m[0][1] * m[2][0] - m[0][0] * m[2][1]) / det;
    inv[2][2] = (m[0][0] * m[1][1] - m[0][1] * m[1][0]) / det;
    return 1;
}

SFDEF sf_result sf_sp_lattice_init(sf_context *ctx, sf_sp_lattice *lat, int l, int m, int n,
                                   const float origin[3], const float axes[3][3])
{
    int i, j, k, c;
    double inv[3][3];
    memset(lat, 0, sizeof *lat);
    if (l < 1 || m < 1 || n < 1 || l > SF_SP_MAX_DEGREE || m > SF_SP_MAX_DEGREE || n > SF_SP_MAX_DEGREE)
        return sf_error(ctx, SF_ERR_RANGE, "lattice: degrees %d, %d, %d outside [1, %d]", l, m, n, SF_SP_MAX_DEGREE);
    if (!origin || !axes || !sf__finite3(origin) || !sf__finite3(axes[0]) || !sf__finite3(axes[1]) || !sf__finite3(axes[2]))
        return sf_error(ctx, SF_ERR_INVALID, "lattice: origin and axes must be finite");
    lat->l = l; lat->m = m; lat->n = n;
    memcpy(lat->origin, origin, sizeof lat->origin);
    memcpy(lat->axes, axes, sizeof lat->axes);
    if (!sf__sp_inverse(lat, inv)) { memset(lat, 0, sizeof *lat); return sf_error(ctx, SF_ERR_INVALID, "lattice: the axes are linearly dependent"); }
    lat->control = (float *)sf__alloc(ctx, (size_t)(l + 1) * (m + 1) * (n + 1) * 3, sizeof(float));
    if (!lat->control) { memset(lat, 0, sizeof *lat); return SF_ERR_NOMEM; }
    for (i = 0; i <= l; i++)
        for (j = 0; j <= m; j++)
            for (k = 0; k <= n; k++)
                for (c = 0; c < 3; c++)
                    lat->control[(((size_t)i * (m + 1) + j) * (n + 1) + k) * 3 + c] =
                        (float)(origin[c] + (double)i / l * axes[0][c] + (double)j / m * axes[1][c] + (double)k / n * axes[2][c]);
    return SF_OK;
}

SFDEF sf_result sf_sp_lattice_deform(sf_context *ctx, const sf_sp_lattice *lat, const float *points, int n, float *out)
{
    double inv[3][3], ws[SF_SP_MAX_DEGREE + 1], wt[SF_SP_MAX_DEGREE + 1], wu[SF_SP_MAX_DEGREE + 1];
    int p, i, j, k, c;
    sf_result r = sf__check_points(ctx, "lattice deform", points, n);
    if (r != SF_OK) return r;
    if (!lat->control || !sf__sp_inverse(lat, inv)) return sf_error(ctx, SF_ERR_INVALID, "lattice deform: lattice not initialized");
    for (p = 0; p < n; p++) {
        const float *x = points + 3 * (size_t)p;
        double d[3], stu[3], acc[3] = {0, 0, 0};
        for (c = 0; c < 3; c++) d[c] = (double)x[c] - lat->origin[c];
        for (c = 0; c < 3; c++) stu[c] = inv[c][0] * d[0] + inv[c][1] * d[1] + inv[c][2] * d[2];
        if (stu[0] < 0 || stu[0] > 1 || stu[1] < 0 || stu[1] > 1 || stu[2] < 0 || stu[2] > 1) {
            for (c = 0; c < 3; c++) out[3 * (size_t)p + c] = x[c];
            continue;
        }
        sf__bernstein(lat->l, stu[0], ws);
        sf__bernstein(lat->m, stu[1], wt);
        sf__bernstein(lat->n, stu[2], wu);
        for (i = 0; i <= lat->l; i++)
            for (j = 0; j <= lat->m; j++)
                for (k = 0; k <= lat->n; k++) {
                    const float *cp = lat->control + (((size_t)i * (lat->m + 1) + j) * (lat->n + 1) + k) * 3;
                    double w = ws[i] * wt[j] * wu[k];
                    acc[0] += w * cp[0]; acc[1] += w * cp[1]; acc[2] += w * cp[2];
                }
        for (c = 0; c < 3; c++) out[3 * (size_t)p + c] = (float)acc[c];
    }
    return SF_OK;
}

SFDEF void sf_sp_lattice_free(sf_sp_lattice *lat)
{
    SF_FREE(lat->control);
    memset(lat, 0, sizeof *lat);
}

/* --- ray casting ------------------------------------------------------------------------------ */
#define SF__BVH_BINS 16
#define SF__BVH_LEAF 4
#define SF__BVH_STACK 128   /* below depth 48 SAH splits, then splits by count: depth < 48 + 28 */

typedef struct sf__bvh_bin { float lo[3], hi[3]; int count; } sf__bvh_bin;

static void sf__box_empty(float lo[3], float hi[3])
{
    lo[0] = lo[1] = lo[2] = FLT_MAX;
    hi[0] = hi[1] = hi[2] = -FLT_MAX;
}
static void sf__box_grow(float lo[3], float hi[3], const float *plo, const float *phi)
{
    int k;
    for (k = 0; k < 3; k++) {   /* select, not branch: min/max instructions in the binning loop */
        lo[k] = plo[k] < lo[k] ? plo[k] : lo[k];
        hi[k] = phi[k] > hi[k] ? phi[k] : hi[k];
    }
}
static float sf__box_area(const float lo[3], const float hi[3])
{
    float dx = hi[0] - lo[0], dy = hi[1] - lo[1], dz = hi[2] - lo[2];
    if (dx < 0) return 0;
    return dx * dy + dy * dz + dz * dx;
}

/* A triangle during the build: its box, centroid and face, moved as the nodes are split. */
typedef struct sf__bvh_item { float lo[3], hi[3], c[3]; int32_t face; } sf__bvh_item;

SFDEF sf_result sf_bvh_build(sf_context *ctx, const sf_mesh *m, sf_bvh *out)
{
    sf__bvh_item *it = NULL;
    int32_t *stack = NULL;     /* (node, depth) pairs */
    int T, f, k, sp = 0;
    sf_result r;
    memset(out, 0, sizeof *out);
    if (!m || m->n_faces < 1) return sf_error(ctx, SF_ERR_INVALID, "bvh: the mesh has no faces");
    if ((r = sf_mesh_validate(ctx, m)) != SF_OK) return r;
    T = m->n_faces;
    it = (sf__bvh_item *)sf__alloc(ctx, (size_t)T, sizeof(sf__bvh_item));
    stack = (int32_t *)sf__alloc(ctx, 2 * SF__BVH_STACK, sizeof(int32_t));
    out->nodes = (sf_bvh_node *)sf__alloc(ctx, 2 * (size_t)T, sizeof(sf_bvh_node));
    out->tri = (float *)sf__alloc(ctx, (size_t)T, 9 * sizeof(float));
    out->face = (int32_t *)sf__alloc(ctx, (size_t)T, sizeof(int32_t));
    if (!it || !stack || !out->nodes || !out->tri || !out->face) { r = SF_ERR_NOMEM; goto fail; }
    for (f = 0; f < T; f++) {
        const int32_t *t = m->faces + 3 * (size_t)f;
        sf__bvh_item *q = &it[f];
        sf__box_empty(q->lo, q->hi);
        for (k = 0; k < 3; k++) sf__box_grow(q->lo, q->hi, m->positions + 3 * (size_t)t[k], m->positions + 3 * (size_t)t[k]);
        for (k = 0; k < 3; k++) q->c[k] = 0.5f * (q->lo[k] + q->hi[k]);
        q->face = f;
    }
    out->n_nodes = 1;
    out->nodes[0].first = 0;
    out->nodes[0].count = T;
    stack[0] = 0; stack[1] = 0; sp = 1;
    while (sp > 0) {
        int depth = stack[2 * (sp - 1) + 1];
        sf_bvh_node *nd = &out->nodes[stack[2 * --sp]];
        sf__bvh_bin bins[3][SF__BVH_BINS];
        float clo[3], chi[3], scale[3], best_cost = FLT_MAX;
        int first = nd->first, count = nd->count, i, b, best_axis = -1, best_split = 0, mid;
        sf__box_empty(nd->lo, nd->hi);
        sf__box_empty(clo, chi);
        for (i = first; i < first + count; i++) {
            sf__box_grow(nd->lo, nd->hi, it[i].lo, it[i].hi);
            sf__box_grow(clo, chi, it[i].c, it[i].c);
        }
        if (count <= SF__BVH_LEAF) continue;
        /* binned surface-area heuristic over the centroids' box, the three axes in one pass */
        for (k = 0; k < 3; k++) {
            double sd = chi[k] > clo[k] ? SF__BVH_BINS / ((double)chi[k] - clo[k]) : 0;
            scale[k] = sd < 1e30 ? (float)sd : 0.0f;   /* a degenerate extent: no split on this axis */
            for (b = 0; b < SF__BVH_BINS; b++) { bins[k][b].count = 0; sf__box_empty(bins[k][b].lo, bins[k][b].hi); }
        }
        for (i = first; i < first + count; i++)
            for (k = 0; k < 3; k++) {
                float fb = (it[i].c[k] - clo[k]) * scale[k];
                int bi = fb < SF__BVH_BINS - 1 ? (int)fb : SF__BVH_BINS - 1;   /* compared first: inf/NaN go last */
                sf__bvh_bin *bn;
                if (bi > SF__BVH_BINS - 1) bi = SF__BVH_BINS - 1;
                if (bi < 0) bi = 0;
                bn = &bins[k][bi];
                bn->count++;
                sf__box_grow(bn->lo, bn->hi, it[i].lo, it[i].hi);
            }
        for (k = 0; k < 3; k++) {
            float llo[3], lhi[3], rlo[3], rhi[3], larea[SF__BVH_BINS];
            int lcount[SF__BVH_BINS], nl = 0, nr = 0;
            if (scale[k] == 0) continue;
            sf__box_empty(llo, lhi);
            for (b = 0; b < SF__BVH_BINS - 1; b++) {
                nl += bins[k][b].count;
                if (bins[k][b].count) sf__box_grow(llo, lhi, bins[k][b].lo, bins[k][b].hi);
                lcount[b] = nl;
                larea[b] = sf__box_area(llo, lhi);
            }
            sf__box_empty(rlo, rhi);
            for (b = SF__BVH_BINS - 1; b > 0; b--) {
                float cost;
                nr += bins[k][b].count;
                if (bins[k][b].count) sf__box_grow(rlo, rhi, bins[k][b].lo, bins[k][b].hi);
                if (lcount[b - 1] == 0 || nr == 0) continue;
                cost = larea[b - 1] * lcount[b - 1] + sf__box_area(rlo, rhi) * nr;
                if (cost < best_cost) { best_cost = cost; best_axis = k; best_split = b; }
            }
        }
        if (depth >= SF__BVH_STACK / 2 - 16) best_axis = -1;   /* deep: split by count, bounding the depth */
        if (best_axis >= 0) {
            int a = first, z = first + count - 1;
            while (a <= z) {
                float fb = (it[a].c[best_axis] - clo[best_axis]) * scale[best_axis];
                int bi = fb < SF__BVH_BINS - 1 ? (int)fb : SF__BVH_BINS - 1;
                if (bi > SF__BVH_BINS - 1) bi = SF__BVH_BINS - 1;
                if (bi < best_split) a++;
                else { sf__bvh_item t = it[a]; it[a] = it[z]; it[z] = t; z--; }
            }
            mid = a;
        } else {
            mid = first + count / 2;      /* all centroids equal: split by count */
        }
        if (mid == first || mid == first + count) mid = first + count / 2;
        if (sp + 2 > SF__BVH_STACK) { r = sf_error(ctx, SF_ERR_UNSUPPORTED, "bvh: tree too deep"); goto fail; }
        nd->first = out->n_nodes;
        nd->count = 0;
        out->nodes[out->n_nodes].first = first;
        out->nodes[out->n_nodes].count = mid - first;
        out->nodes[out->n_nodes + 1].first = mid;
        out->nodes[out->n_nodes + 1].count = first + count - mid;
        stack[2 * sp] = out->n_nodes + 1; stack[2 * sp + 1] = depth + 1; sp++;
        stack[2 * sp] = out->n_nodes; stack[2 * sp + 1] = depth + 1; sp++;
        out->n_nodes += 2;
    }
    for (f = 0; f < T; f++) {
        const int32_t *t = m->faces + 3 * (size_t)it[f].face;
        const float *a = m->positions + 3 * (size_t)t[0], *b = m->positions + 3 * (size_t)t[1], *c = m->positions + 3 * (size_t)t[2];
        float *d = out->tri + 9 * (size_t)f;
        for (k = 0; k < 3; k++) { d[k] = a[k]; d[3 + k] = b[k] - a[k]; d[6 + k] = c[k] - a[k]; }
        out->face[f] = it[f].face;
    }
    out->n_tris = T;
    SF_FREE(it); SF_FREE(stack);
    return SF_OK;
fail:
    SF_FREE(it); SF_FREE(stack);
    sf_bvh_free(out);
    return r;
}

SFDEF void sf_bvh_free(sf_bvh *b)
{
    SF_FREE(b->nodes);
    SF_FREE(b->tri);
    SF_FREE(b->face);
    memset(b, 0, sizeof *b);
}

/* Ray / triangle (Moller-Trumbore, both sides). Barycentrics slightly outside [0, 1] (by 1e-6)
   still count, so a ray through a shared edge cannot slip between the two triangles. */
static int sf__ray_tri(const float *o, const float *d, const float *tri, float *t, float *u, float *v)
{
    const float *e1 = tri + 3, *e2 = tri + 6;
    float px = d[1] * e2[2] - d[2] * e2[1], py = d[2] * e2[0] - d[0] * e2[2], pz = d[0] * e2[1] - d[1] * e2[0];
    float det = e1[0] * px + e1[1] * py + e1[2] * pz, inv, sx, sy, sz, qx, qy, qz;
    const float eps = 1e-6f;
    if (det == 0) return 0;
    inv = 1.0f / det;
    sx = o[0] - tri[0]; sy = o[1] - tri[1]; sz = o[2] - tri[2];
    *u = (sx * px + sy * py + sz * pz) * inv;
    if (*u < -eps || *u > 1 + eps) return 0;
    qx = sy * e1[2] - sz * e1[1]; qy = sz * e1[0] - sx * e1[2]; qz = sx * e1[1] - sy * e1[0];
    *v = (d[0] * qx + d[1] * qy + d[2] * qz) * inv;
    if (*v < -eps || *u + *v > 1 + eps) return 0;
    *t = (e2[0] * qx + e2[1] * qy + e2[2] * qz) * inv;
    return 1;
}

static float sf__ray_box(const float *lo, const float *hi, const float *o, const float *inv, float tmax)
{
    float t0 = 0, t1 = tmax;
    int k;
    for (k = 0; k < 3; k++) {
        float a = (lo[k] - o[k]) * inv[k], b = (hi[k] - o[k]) * inv[k];
        if (a > b) { float s = a; a = b; b = s; }
        if (a > t0) t0 = a;
        if (b < t1) t1 = b;
        /* NaN from 0 * inf (a ray in a box face plane) leaves t0 / t1 alone: counted as inside */
    }
    return t0 <= t1 ? t0 : FLT_MAX;
}

SFDEF int sf_bvh_raycast(const sf_bvh *b, const float origin[3], const float dir[3], float t_max, sf_ray_hit *hit)
{
    int32_t stack[SF__BVH_STACK];
    int sp = 0, found = -1, k;
    float inv[3], best = t_max, bu = 0, bv = 0;
    if (!b || b->n_nodes < 1) return 0;
    for (k = 0; k < 3; k++) inv[k] = 1.0f / dir[k];
    if (sf__ray_box(b->nodes[0].lo, b->nodes[0].hi, origin, inv, best) == FLT_MAX) return 0;
    stack[sp++] = 0;
    while (sp > 0) {
        const sf_bvh_node *nd = &b->nodes[stack[--sp]];
        if (nd->count) {
            int i;
            for (i = nd->first; i < nd->first + nd->count; i++) {
                float t, u, v;
                if (sf__ray_tri(origin, dir, b->tri + 9 * (size_t)i, &t, &u, &v) && t > 0 &&
                    (t < best || (t == best && found >= 0 && b->face[i] < b->face[found]) || (t == best && found < 0))) {
                    best = t; bu = u; bv = v; found = i;
                }
            }
        } else {
            const sf_bvh_node *c0 = &b->nodes[nd->first], *c1 = c0 + 1;
            float d0 = sf__ray_box(c0->lo, c0->hi, origin, inv, best), d1 = sf__ray_box(c1->lo, c1->hi, origin, inv, best);
            if (sp + 2 > SF__BVH_STACK) return 0;   /* cannot happen: the build bounds the depth */
            /* push the far child first so the near one is searched first */
            if (d0 <= d1) {
                if (d1 != FLT_MAX) stack[sp++] = nd->first + 1;
                if (d0 != FLT_MAX) stack[sp++] = nd->first;
            } else {
                if (d0 != FLT_MAX) stack[sp++] = nd->first;
                if (d1 != FLT_MAX) stack[sp++] = nd->first + 1;
            }
        }
    }
    if (found < 0) return 0;
    if (hit) {
        float w;
        if (bu < 0) bu = 0;
        if (bv < 0) bv = 0;
        if (bu + bv > 1) { float s = bu + bv; bu /= s; bv /= s; }
        w = 1 - bu - bv;
        hit->t = best;
        hit->face = b->face[found];
        hit->bary[0] = w; hit->bary[1] = bu; hit->bary[2] = bv;
    }
    return 1;
}

/* Closest point of triangle (a, a + e0, a + e1) to p, as barycentric (u on e0, v on e1), by the
   Voronoi region of p: a corner, an edge, or the inside (Ericson, Real-Time Collision Detection,
   5.1.5). Returns the squared distance. */
static double sf__closest_on_tri(const float *tri, const float p[3], double *uo, double *vo)
{
    double ab[3], ac[3], ap[3], d1, d2, d3, d4, d5, d6, va, vb, vc, u, v, den, q[3], r = 0;
    int k;
    for (k = 0; k < 3; k++) { ab[k] = tri[3 + k]; ac[k] = tri[6 + k]; ap[k] = (double)p[k] - tri[k]; }
    d1 = ab[0] * ap[0] + ab[1] * ap[1] + ab[2] * ap[2];
    d2 = ac[0] * ap[0] + ac[1] * ap[1] + ac[2] * ap[2];
    if (d1 <= 0 && d2 <= 0) { u = 0; v = 0; goto out; }                 /* corner a */
    /* b - p = ab - ap; c - p = ac - ap */
    d3 = d1 - (ab[0] * ab[0] + ab[1] * ab[1] + ab[2] * ab[2]);          /* ab . (p - b) */
    d4 = d2 - (ab[0] * ac[0] + ab[1] * ac[1] + ab[2] * ac[2]);          /* ac . (p - b) */
    if (d3 >= 0 && d4 <= d3) { u = 1; v = 0; goto out; }                /* corner b */
    vc = d1 * d4 - d3 * d2;
    if (vc <= 0 && d1 >= 0 && d3 <= 0) { u = d1 / (d1 - d3); v = 0; goto out; }   /* edge ab */
    d5 = d1 - (ab[0] * ac[0] + ab[1] * ac[1] + ab[2] * ac[2]);          /* ab . (p - c) */
    d6 = d2 - (ac[0] * ac[0] + ac[1] * ac[1] + ac[2] * ac[2]);          /* ac . (p - c) */
    if (d6 >= 0 && d5 <= d6) { u = 0; v = 1; goto out; }                /* corner c */
    vb = d5 * d2 - d1 * d6;
    if (vb <= 0 && d2 >= 0 && d6 <= 0) { u = 0; v = d2 / (d2 - d6); goto out; }   /* edge ac */
    va = d3 * d6 - d5 * d4;
    if (va <= 0 && (d4 - d3) >= 0 && (d5 - d6) >= 0) {                  /* edge bc */
        double w = (d4 - d3) / ((d4 - d3) + (d5 - d6));
        u = 1 - w; v = w; goto out;
    }
    den = 1.0 / (va + vb + vc);                                         /* inside */
    u = vb * den; v = vc * den;
out:
    for (k = 0; k < 3; k++) { q[k] = tri[k] + u * ab[k] + v * ac[k] - p[k]; r += q[k] * q[k]; }
    *uo = u; *vo = v;
    return r;
}

static double sf__point_box2(const float lo[3], const float hi[3], const float p[3])
{
    double d = 0;
    int k;
    for (k = 0; k < 3; k++) {
        double e = p[k] < lo[k] ? (double)lo[k] - p[k] : p[k] > hi[k] ? (double)p[k] - hi[k] : 0;
        d += e * e;
    }
    return d;
}

SFDEF int sf_bvh_nearest(const sf_bvh *b, const float p[3], float max_dist, sf_ray_hit *hit)
{
    int32_t stack[SF__BVH_STACK];
    int sp = 0, found = -1;
    double best = max_dist > 0 ? (double)max_dist * max_dist : DBL_MAX, bu = 0, bv = 0;
    if (!b || b->n_nodes < 1) return 0;
    if (sf__point_box2(b->nodes[0].lo, b->nodes[0].hi, p) > best) return 0;
    stack[sp++] = 0;
    while (sp > 0) {
        const sf_bvh_node *nd = &b->nodes[stack[--sp]];
        if (sf__point_box2(nd->lo, nd->hi, p) > best) continue;   /* the bound may have shrunk since the push */
        if (nd->count) {
            int i;
            for (i = nd->first; i < nd->first + nd->count; i++) {
                double u, v, d = sf__closest_on_tri(b->tri + 9 * (size_t)i, p, &u, &v);
                if (d < best || (d == best && (found < 0 || b->face[i] < b->face[found]))) { best = d; bu = u; bv = v; found = i; }
            }
        } else {
            const sf_bvh_node *c0 = &b->nodes[nd->first], *c1 = c0 + 1;
            double d0 = sf__point_box2(c0->lo, c0->hi, p), d1 = sf__point_box2(c1->lo, c1->hi, p);
            if (sp + 2 > SF__BVH_STACK) return 0;   /* cannot happen: the build bounds the depth */
            if (d0 <= d1) {                          /* the near child on top */
                if (d1 <= best) stack[sp++] = nd->first + 1;
                if (d0 <= best) stack[sp++] = nd->first;
            } else {
                if (d0 <= best) stack[sp++] = nd->first;
                if (d1 <= best) stack[sp++] = nd->first + 1;
            }
        }
    }
    if (found < 0) return 0;
    if (hit) {
        hit->t = (float)sqrt(best);
        hit->face = b->face[found];
        hit->bary[0] = (float)(1 - bu - bv); hit->bary[1] = (float)bu; hit->bary[2] = (float)bv;
    }
    return 1;
}

/* --- depth scans ------------------------------------------------------------------------------ */
typedef struct sf__scan_job {
    const sf_bvh *bvh;
    int W, H, stride, cols, rows, n_tasks;
    float eye[3], fwd[3], right[3], up[3], tan_y, aspect, max_depth;
    sf_ray_hit *hits;            /* (rows, cols); face -1 = miss */
} sf__scan_job;

static void sf__scan_task(void *arg, int task)
{
    const sf__scan_job *J = (const sf__scan_job *)arg;
    int r0 = J->rows * task / J->n_tasks, r1 = J->rows * (task + 1) / J->n_tasks, r, c, k;
    for (r = r0; r < r1; r++)
        for (c = 0; c < J->cols; c++) {
            int px = c * J->stride, py = r * J->stride;
            float sx = ((px + 0.5f) / J->W * 2 - 1) * J->tan_y * J->aspect, sy = (1 - (py + 0.5f) / J->H * 2) * J->tan_y, d[3];
            sf_ray_hit *h = &J->hits[(size_t)r * J->cols + c];
            for (k = 0; k < 3; k++) d[k] = J->fwd[k] + sx * J->right[k] + sy * J->up[k];
            if (!sf_bvh_raycast(J->bvh, J->eye, d, J->max_depth, h)) h->face = -1;
        }
}

static void sf__normalize3(float v[3])
{
    float n = sqrtf(v[0] * v[0] + v[1] * v[1] + v[2] * v[2]);
    if (n > 0) { v[0] /= n; v[1] /= n; v[2] /= n; }
}
static void sf__cross3(const float a[3], const float b[3], float c[3])
{
    c[0] = a[1] * b[2] - a[2] * b[1];
    c[1] = a[2] * b[0] - a[0] * b[2];
    c[2] = a[0] * b[1] - a[1] * b[0];
}

SFDEF sf_result sf_depth_scan(sf_context *ctx, const sf_bvh *bvh, const sf_mesh *m, const sf_scan_options *opts,
                              sf_scan *out)
{
    sf_scan_options o;
    sf__scan_job J;
    float fov, len;
    int k, n = 0;
    size_t i, cells;
    memset(out, 0, sizeof *out);
    memset(&o, 0, sizeof o);
    if (opts) o = *opts;
    if (!bvh || bvh->n_nodes < 1 || !m) return sf_error(ctx, SF_ERR_INVALID, "scan: no BVH or mesh");
    if (m->n_faces != bvh->n_tris) return sf_error(ctx, SF_ERR_INVALID, "scan: the mesh is not the BVH's (%d vs %d faces)", m->n_faces, bvh->n_tris);
    if (o.camera.width == 0) o.camera.width = 640;
    if (o.camera.height == 0) o.camera.height = 480;
    if (o.camera.fov_y_degrees == 0) o.camera.fov_y_degrees = 45;
    if (o.stride <= 0) o.stride = 1;
    fov = o.camera.fov_y_degrees;
    if (o.camera.width < 1 || o.camera.height < 1 || o.camera.width > 16384 || o.camera.height > 16384)
        return sf_error(ctx, SF_ERR_RANGE, "scan: image %d x %d outside [1, 16384]", o.camera.width, o.camera.height);
    if (!(fov > 0 && fov < 180)) return sf_error(ctx, SF_ERR_RANGE, "scan: field of view %g outside (0, 180) degrees", (double)fov);
    if (!sf__finite3(o.camera.position) || !sf__finite3(o.camera.target) || !sf__finite3(o.camera.up) || !(o.max_depth >= 0))
        return sf_error(ctx, SF_ERR_INVALID, "scan: camera values must be finite");
    for (k = 0; k < 3; k++) J.fwd[k] = o.camera.target[k] - o.camera.position[k];
    len = sqrtf(J.fwd[0] * J.fwd[0] + J.fwd[1] * J.fwd[1] + J.fwd[2] * J.fwd[2]);
    if (!(len > 0)) return sf_error(ctx, SF_ERR_INVALID, "scan: camera position equals the target");
    sf__normalize3(J.fwd);
    memcpy(J.up, o.camera.up, sizeof J.up);
    if (J.up[0] == 0 && J.up[1] == 0 && J.up[2] == 0) {
        J.up[1] = 1;
        if (fabsf(J.fwd[1]) > 0.999f) { J.up[1] = 0; J.up[2] = 1; }
    }
    sf__cross3(J.fwd, J.up, J.right);
    if (!(J.right[0] * J.right[0] + J.right[1] * J.right[1] + J.right[2] * J.right[2] > 1e-12f))
        return sf_error(ctx, SF_ERR_INVALID, "scan: the up vector is parallel to the viewing direction");
    sf__normalize3(J.right);
    sf__cross3(J.right, J.fwd, J.up);
    J.bvh = bvh;
    memcpy(J.eye, o.camera.position, sizeof J.eye);
    J.W = o.camera.width; J.H = o.camera.height; J.stride = o.stride;
    J.cols = (J.W + o.stride - 1) / o.stride;
    J.rows = (J.H + o.stride - 1) / o.stride;
    J.tan_y = tanf(fov * 0.5f * 3.14159265358979f / 180);
    J.aspect = (float)J.W / J.H;
    /* t is along the unnormalized ray fwd + ...: depth along the optical axis, as a sensor reports */
    J.max_depth = o.max_depth > 0 ? o.max_depth : FLT_MAX;
    cells = (size_t)J.rows * J.cols;
    J.hits = (sf_ray_hit *)sf__alloc(ctx, cells, sizeof(sf_ray_hit));
    if (!J.hits) return SF_ERR_NOMEM;
    J.n_tasks = ctx->parallel_for ? (J.rows < 32 ? J.rows : 32) : 1;
    sf_parallel_run(ctx, J.n_tasks, sf__scan_task, &J);
    for (i = 0; i < cells; i++) n += J.hits[i].face >= 0;
    out->points = (float *)sf__alloc(ctx, (size_t)n + 1, 3 * sizeof(float));
    out->normals = (float *)sf__alloc(ctx, (size_t)n + 1, 3 * sizeof(float));
    out->bary = (float *)sf__alloc(ctx, (size_t)n + 1, 3 * sizeof(float));
    out->face = (int32_t *)sf__alloc(ctx, (size_t)n + 1, sizeof(int32_t));
    out->pixel = (int32_t *)sf__alloc(ctx, (size_t)n + 1, sizeof(int32_t));
    if (!out->points || !out->normals || !out->bary || !out->face || !out->pixel) {
        SF_FREE(J.hits);
        sf_scan_free(out);
        return SF_ERR_NOMEM;
    }
    for (i = 0, n = 0; i < cells; i++) {
        const sf_ray_hit *h = &J.hits[i];
        const int32_t *t;
        float e1[3], e2[3], *nn = out->normals + 3 * (size_t)n, dot = 0;
        int r = (int)(i / J.cols), c = (int)(i % J.cols);
        if (h->face < 0) continue;
        t = m->faces + 3 * (size_t)h->face;
        out->face[n] = h->face;
        out->pixel[n] = r * o.stride * J.W + c * o.stride;
        for (k = 0; k < 3; k++) {
            const float *a = m->positions + 3 * (size_t)t[0], *b = m->positions + 3 * (size_t)t[1], *cc = m->positions + 3 * (size_t)t[2];
            out->bary[3 * (size_t)n + k] = h->bary[k];
            out->points[3 * (size_t)n + k] = h->bary[0] * a[k] + h->bary[1] * b[k] + h->bary[2] * cc[k];
            e1[k] = b[k] - a[k];
            e2[k] = cc[k] - a[k];
        }
        sf__cross3(e1, e2, nn);
        sf__normalize3(nn);
        for (k = 0; k < 3; k++) dot += nn[k] * (out->points[3 * (size_t)n + k] - J.eye[k]);
        if (dot > 0) { nn[0] = -nn[0]; nn[1] = -nn[1]; nn[2] = -nn[2]; }
        n++;
    }
    out->n_points = n;
    SF_FREE(J.hits);
    return SF_OK;
}

SFDEF void sf_scan_free(sf_scan *s)
{
    SF_FREE(s->points); SF_FREE(s->normals); SF_FREE(s->face); SF_FREE(s->bary); SF_FREE(s->pixel);
    memset(s, 0, sizeof *s);
}

SFDEF void sf_camera_around(const sf_cube *cube, sf_rng *rng, float fov_y_degrees, sf_camera *cam)
{
    double z = 2 * sf_rng_uniform_double(rng) - 1, phi = 2 * 3.14159265358979 * sf_rng_uniform_double(rng);
    double s = sqrt(1 - z * z), dir[3], radius = 0, dist;
    int k;
    if (fov_y_degrees <= 0 || fov_y_degrees >= 180) fov_y_degrees = 45;
    dir[0] = s * cos(phi); dir[1] = z; dir[2] = s * sin(phi);   /* y is the usual up: z is the height */
    memset(cam, 0, sizeof *cam);
    for (k = 0; k < 3; k++) {
        double h = 0.5 * ((double)cube->hi[k] - cube->lo[k]);
        radius += h * h;
    }
    radius = sqrt(radius);
    dist = radius / sin(0.5 * fov_y_degrees * 3.14159265358979 / 180);
    for (k = 0; k < 3; k++) {
        cam->target[k] = 0.5f * (cube->lo[k] + cube->hi[k]);
        cam->position[k] = (float)(cam->target[k] + dist * dir[k]);
    }
    cam->width = 640;
    cam->height = 480;
    cam->fov_y_degrees = fov_y_degrees;
}

SFDEF sf_result sf_mesh_points_at(sf_context *ctx, const sf_mesh *m, const int32_t *face, const float *bary, int n,
                                  float *out)
{
    int i, k;
    for (i = 0; i < n; i++) {
        const int32_t *t;
        const float *w = bary + 3 * (size_t)i;
        if (face[i] < 0 || face[i] >= m->n_faces) return sf_error(ctx, SF_ERR_RANGE, "points at: face %d of point %d out of range", (int)face[i], i);
        t = m->faces + 3 * (size_t)face[i];
        for (k = 0; k < 3; k++)
            out[3 * (size_t)i + k] = w[0] * m->positions[3 * (size_t)t[0] + k] + w[1] * m->positions[3 * (size_t)t[1] + k] +
                                     w[2] * m->positions[3 * (size_t)t[2] + k];
    }
    return SF_OK;
}

/* --- marching cubes ---------------------------------------------------------------------------
   No case table: each cell builds its polygons from its six faces. Walking a face's corners
   counter-clockwise seen from outside the cell, every sign change is a crossing; a segment runs
   from an outside->inside crossing to an inside->outside one, which orients the surface with the
   inside on the left. A face with four crossings is ambiguous: the bilinear saddle decides
   whether its inside corners connect. The segments chain into loops (every crossing starts one
   segment and ends another), and each loop becomes a fan. A fan diagonal between two crossings of
   one face could be shared with the neighbor cell, so the apex is chosen to avoid such
   diagonals, with a center vertex when no apex can. Corners: id = dx + 2 dy + 4 dz. */
typedef struct sf__mc {
    const float *values;
    int nx, ny, nz, NY, NZ;      /* NY, NZ: padded sizes (ny + 2, nz + 2) */
    float iso;
    float origin[3], spacing;
    int32_t *xe, *ye[2], *ze[2]; /* crossing vertex of each grid edge, by padded sample; -1 none */
    sf__vec pos, tri;
    int failed;
} sf__mc;

/* Value at padded sample (I, J, K) minus iso; outside the grid: -1 (below iso). */
static float sf__mc_val(const sf__mc *M, int I, int J, int K, int *virt)
{
    if (I < 1 || J < 1 || K < 1 || I > M->nx || J > M->ny || K > M->nz) { *virt = 1; return -1.0f; }
    *virt = 0;
    return M->values[((size_t)(I - 1) * M->ny + (J - 1)) * M->nz + (K - 1)] - M->iso;
}

static int32_t sf__mc_vertex(sf__mc *M, int I, int J, int K, int axis, int layer_bit, float fa, int va, float fb, int vb)
{
    int32_t *slot;
    size_t jk = (size_t)J * M->NZ + K;
    float *p, t;
    double base[3];
    if (axis == 0) slot = &M->xe[jk];
    else if (axis == 1) slot = &M->ye[layer_bit][jk];
    else slot = &M->ze[layer_bit][jk];
    if (*slot >= 0) return *slot;
    /* a crossing with a virtual sample sits halfway (the virtual value is arbitrary) */
    t = (va || vb) ? 0.5f : fa / (fa - fb);
    p = (float *)sf__vec_push(&M->pos, 3);
    if (!p) { M->failed = 1; return 0; }
    base[0] = I - 1; base[1] = J - 1; base[2] = K - 1;
    base[axis] += t;
    p[0] = (float)(M->origin[0] + base[0] * M->spacing);
    p[1] = (float)(M->origin[1] + base[1] * M->spacing);
    p[2] = (float)(M->origin[2] + base[2] * M->spacing);
    *slot = (int32_t)(M->pos.n / 3 - 1);
    return *slot;
}

static void sf__mc_tri(sf__mc *M, int32_t a, int32_t b, int32_t c)
{
    int32_t *t = (int32_t *)sf__vec_push(&M->tri, 3);
    if (!t) { M->failed = 1; return; }
    t[0] = a; t[1] = b; t[2] = c;
}

/* The cell tables, made at the start of each call (a few hundred operations). */
typedef struct sf__mc_tables {
    int face_corner[6][4];       /* CCW seen from outside */
    int edge_of[8][8];           /* cell edge id of a corner pair, -1 if none */
    int edge_c0[12], edge_axis[12];
    int edge_faces[12];          /* bit mask of the two faces holding the edge */
} sf__mc_tables;

static void sf__mc_make_tables(sf__mc_tables *T)
{
    int a, s, c, e = 0, f, q;
    for (a = 0; a < 8; a++) for (c = 0; c < 8; c++) T->edge_of[a][c] = -1;
    for (a = 0; a < 3; a++)
        for (c = 0; c < 8; c++)
            if (!(c >> a & 1)) {
                int c1 = c | 1 << a;
                T->edge_of[c][c1] = T->edge_of[c1][c] = e;
                T->edge_c0[e] = c;
                T->edge_axis[e] = a;
                T->edge_faces[e] = 0;
                e++;
            }
    for (a = 0; a < 3; a++)
        for (s = 0; s < 2; s++) {
            int b = (a + 1) % 3, cc = (a + 2) % 3;
            /* (b, c) bits (0,0) (1,0) (1,1) (0,1) is CCW around +e_a */
            int ord[4][2] = {{0, 0}, {1, 0}, {1, 1}, {0, 1}};
            f = 2 * a + s;
            for (q = 0; q < 4; q++) {
                int qq = s ? q : (4 - q) % 4;
                T->face_corner[f][q] = s << a | ord[qq][0] << b | ord[qq][1] << cc;
            }
        }
    for (f = 0; f < 6; f++)
        for (q = 0; q < 4; q++) {
            int ee = T->edge_of[T->face_corner[f][q]][T->face_corner[f][(q + 1) % 4]];
            T->edge_faces[ee] |= 1 << f;
        }
}

static void sf__mc_cell(sf__mc *M, const sf__mc_tables *T, int I, int J, int K)
{
    float fv[8];
    int virt[8], inside = 0, c, f, q, nxt[12], seen[12], e;
    for (c = 0; c < 8; c++) {
        fv[c] = sf__mc_val(M, I + (c & 1), J + (c >> 1 & 1), K + (c >> 2 & 1), &virt[c]);
        if (fv[c] > 0) inside |= 1 << c;
    }
    if (inside == 0 || inside == 255) return;
    for (e = 0; e < 12; e++) { nxt[e] = -1; seen[e] = 0; }
    for (f = 0; f < 6; f++) {
        int cr[4], type[4], nc = 0;       /* crossings in walking order; type 1: outside -> inside */
        for (q = 0; q < 4; q++) {
            int a = T->face_corner[f][q], b = T->face_corner[f][(q + 1) % 4];
            int ia = inside >> a & 1, ib = inside >> b & 1;
            if (ia != ib) { cr[nc] = T->edge_of[a][b]; type[nc] = ib; nc++; }
        }
        if (nc == 2) {
            if (type[0]) nxt[cr[0]] = cr[1]; else nxt[cr[1]] = cr[0];
        } else if (nc == 4) {
            const int *fc = T->face_corner[f];
            int connect = 0, p;
            if (!virt[fc[0]] && !virt[fc[1]] && !virt[fc[2]] && !virt[fc[3]]) {
                /* corners 0, 2 form one diagonal, 1, 3 the other; the saddle's sign compares them */
                float d02 = fv[fc[0]] * fv[fc[2]], d13 = fv[fc[1]] * fv[fc[3]];
                int in02 = inside >> fc[0] & 1;
                connect = in02 ? d02 > d13 : d13 > d02;
            }
            for (p = 0; p < 4; p++)
                if (type[p]) nxt[cr[p]] = cr[connect ? (p + 3) % 4 : (p + 1) % 4];
        }
    }
    for (e = 0; e < 12; e++) {
        int loop[12], vid[12], n = 0, x = e, apex, k, best = -1;
        if (nxt[e] < 0 || seen[e]) continue;
        while (!seen[x] && n < 12) {
            int c0 = T->edge_c0[x], a = T->edge_axis[x], c1 = c0 | 1 << a;
            int I0 = I + (c0 & 1), J0 = J + (c0 >> 1 & 1), K0 = K + (c0 >> 2 & 1);
            seen[x] = 1;
            loop[n] = x;
            /* y and z edges live in the layer of their x; x edges between the slab's layers */
            vid[n] = sf__mc_vertex(M, I0, J0, K0, a, I0 & 1, fv[c0], virt[c0], fv[c1], virt[c1]);
            n++;
            x = nxt[x];
            if (x < 0) { M->failed = 2; return; }
        }
        if (n < 3) { M->failed = 2; return; }
        for (apex = 0; apex < n && best < 0; apex++) {
            int ok = 1;
            for (k = 2; k <= n - 2 && ok; k++)
                if (T->edge_faces[loop[apex]] & T->edge_faces[loop[(apex + k) % n]]) ok = 0;
            if (ok) best = apex;
        }
        if (best >= 0) {
            for (k = 1; k + 1 < n; k++) sf__mc_tri(M, vid[best], vid[(best + k) % n], vid[(best + k + 1) % n]);
        } else {
            float cen[3] = {0, 0, 0}, *p;
            int32_t ci;
            for (k = 0; k < n; k++) {
                const float *v = (const float *)M->pos.p + 3 * (size_t)vid[k];
                cen[0] += v[0] / n; cen[1] += v[1] / n; cen[2] += v[2] / n;
            }
            p = (float *)sf__vec_push(&M->pos, 3);
            if (!p) { M->failed = 1; return; }
            p[0] = cen[0]; p[1] = cen[1]; p[2] = cen[2];
            ci = (int32_t)(M->pos.n / 3 - 1);
            for (k = 0; k < n; k++) sf__mc_tri(M, ci, vid[k], vid[(k + 1) % n]);
        }
    }
}

SFDEF sf_result sf_marching_cubes(sf_context *ctx, const float *values, int nx, int ny, int nz, float iso,
                                  const float origin[3], float spacing, sf_mesh *out)
{
    sf__mc M;
    sf__mc_tables T;
    size_t layer, i, n;
    int I, J, K;
    sf_result r = SF_OK;
    memset(out, 0, sizeof *out);
    if (!values || nx < 1 || ny < 1 || nz < 1 || nx > 4096 || ny > 4096 || nz > 4096)
        return sf_error(ctx, SF_ERR_INVALID, "marching cubes: grid %d x %d x %d outside [1, 4096]", nx, ny, nz);
    if (!origin || !sf__finite3(origin) || !isfinite(spacing) || !(spacing > 0) || !isfinite(iso))
        return sf_error(ctx, SF_ERR_INVALID, "marching cubes: origin, spacing (> 0) and iso must be finite");
    {
        int k, dims[3];
        dims[0] = nx; dims[1] = ny; dims[2] = nz;
        for (k = 0; k < 3; k++)
            if (!(fabs((double)origin[k]) + (dims[k] + 1.0) * spacing < FLT_MAX))
                return sf_error(ctx, SF_ERR_RANGE, "marching cubes: the grid's extent does not fit float32");
    }
    n = (size_t)nx * ny * nz;
    for (i = 0; i < n; i++)
        if (!isfinite(values[i])) return sf_error(ctx, SF_ERR_INVALID, "marching cubes: value %lu is not finite", (unsigned long)i);
    memset(&M, 0, sizeof M);
    M.values = values; M.nx = nx; M.ny = ny; M.nz = nz; M.NY = ny + 2; M.NZ = nz + 2;
    M.iso = iso; M.spacing = spacing;
    memcpy(M.origin, origin, sizeof M.origin);
    M.pos.elem = sizeof(float);
    M.tri.elem = sizeof(int32_t);
    layer = (size_t)M.NY * M.NZ;
    M.xe = (int32_t *)sf__alloc(ctx, 5 * layer, sizeof(int32_t));
    if (!M.xe) return SF_ERR_NOMEM;
    M.ye[0] = M.xe + layer; M.ye[1] = M.xe + 2 * layer; M.ze[0] = M.xe + 3 * layer; M.ze[1] = M.xe + 4 * layer;
    for (i = 0; i < 5 * layer; i++) M.xe[i] = -1;
    sf__mc_make_tables(&T);
    /* cells between padded samples I and I + 1, I in [0, nx]: the virtual border closes the mesh */
    for (I = 0; I <= nx && !M.failed; I++) {
        for (J = 0; J <= ny && !M.failed; J++)
            for (K = 0; K <= nz && !M.failed; K++) sf__mc_cell(&M, &T, I, J, K);
        /* layer I is done: its slots take layer I + 2; the x edges take the next slab's */
        for (i = 0; i < layer; i++) { M.xe[i] = -1; M.ye[I & 1][i] = -1; M.ze[I & 1][i] = -1; }
    }
    SF_FREE(M.xe);
    if (M.failed || M.pos.n / 3 > (size_t)INT_MAX || M.tri.n / 3 > (size_t)INT_MAX) {
        SF_FREE(M.pos.p); SF_FREE(M.tri.p);
        if (M.failed == 2) return sf_error(ctx, SF_ERR_INVALID, "marching cubes: inconsistent cell (internal error)");
        return sf_error(ctx, SF_ERR_NOMEM, "marching cubes: out of memory");
    }
    out->n_vertices = (int)(M.pos.n / 3);
    out->n_faces = (int)(M.tri.n / 3);
    out->positions = (float *)M.pos.p;
    out->faces = (int32_t *)M.tri.p;
    if (!out->positions) out->positions = (float *)sf__alloc(ctx, 3, sizeof(float));
    if (!out->faces) out->faces = (int32_t *)sf__alloc(ctx, 3, sizeof(int32_t));
    if (!out->positions || !out->faces) { sf_mesh_free(out); r = SF_ERR_NOMEM; }
    return r;
}

/* ============================================================================================== */
/* === flow networks (F1/F2/S1/S2) ============================================================== */
/* ============================================================================================== */
#ifndef SF_NO_FLOW

SFDEF const char *sf_flow_arch_name(sf_flow_arch arch)
{
    switch (arch) {
    case SF_FLOW_F1_16: return "F1-16";
    case SF_FLOW_F2_16: return "F2-16";
    case SF_FLOW_F1_32: return "F1-32";
    case SF_FLOW_F2_32: return "F2-32";
    case SF_FLOW_S1_32: return "S1-32";
    case SF_FLOW_S2_32: return "S2-32";
    default: return "?";
    }
}

SFDEF int sf_flow_arch_from_name(const char *name)
{
    int a, i;
    for (a = 0; name && a < SF_FLOW_ARCH_COUNT; a++) {
        const char *s = sf_flow_arch_name((sf_flow_arch)a);
        for (i = 0; s[i] && (name[i] == s[i] || (name[i] >= 'a' && name[i] - 32 == s[i])); i++) {}
        if (!s[i] && !name[i]) return a;
    }
    return -1;
}

/* The layer list builder: slot 0 is the voxel grid, slot 1 the intentions. */
typedef struct sf__flow_builder {
    sf_flownet *net;
    int ch[SF_FLOW_MAX_LAYERS + 2], res[SF_FLOW_MAX_LAYERS + 2];
} sf__flow_builder;

static int sf__flow_add(sf__flow_builder *fb, sf_flow_layer_kind kind, const char *name, int a, int b, int c,
                        int channels, int bn_act, int role)
{
    sf_flownet *net = fb->net;
    sf_flow_layer *l = &net->layers[net->n_layers++];
    int s = net->n_slots++, r = fb->res[a];
    SF_ASSERT(net->n_layers <= SF_FLOW_MAX_LAYERS);
    memset(l, 0, sizeof *l);
    l->kind = kind;
    snprintf(l->name, sizeof l->name, "%s", name);
    l->in[0] = a; l->in[1] = b; l->in[2] = c;
    l->n_in = c >= 0 ? 3 : b >= 0 ? 2 : 1;
    l->out = s;
    l->in_channels = fb->ch[a];
    l->bn_act = bn_act;
    l->role = role;
    switch (kind) {
    case SF_FLOW_POOL: channels = fb->ch[a]; r /= 2; break;
    case SF_FLOW_UNPOOL: channels = fb->ch[a]; r *= 2; break;
    case SF_FLOW_UPCONV: r *= 2; break;
    case SF_FLOW_LINEAR: l->in_channels = fb->ch[a] * (r ? r * r * r : 1); r = 0; break;
    case SF_FLOW_CONCAT: channels = fb->ch[a] + fb->ch[b] + (c >= 0 ? fb->ch[c] : 0); break;
    case SF_FLOW_RESHAPE: r = 4; channels = fb->ch[a] / 64; break;
    default: break;
    }
    l->channels = channels;
    l->res = r;
    fb->ch[s] = channels;
    fb->res[s] = r;
    return s;
}

/* The six networks of SPEC.md. */
static void sf__flow_layers(sf_flownet *net)
{
    sf__flow_builder fb;
    int big = net->res == 32, two = net->arch == SF_FLOW_F2_16 || net->arch == SF_FLOW_F2_32 || net->arch == SF_FLOW_S2_32;
    int e32 = -1, e16, e8, x, shape, intent, p8, p16, c;
    memset(&fb, 0, sizeof fb);
    fb.net = net;
    net->n_layers = 0;
    net->n_slots = 2;
    fb.ch[0] = 1; fb.res[0] = net->res;
    fb.ch[1] = net->n_intentions; fb.res[1] = 0;
    /* encoder */
    if (big) {
        e32 = sf__flow_add(&fb, SF_FLOW_CONV, "enc32", 0, -1, -1, 32, 1, 0);
        x = sf__flow_add(&fb, SF_FLOW_POOL, "pool32", e32, -1, -1, 0, 0, 0);
        e16 = sf__flow_add(&fb, SF_FLOW_CONV, "enc16", x, -1, -1, 64, 1, 0);
    } else {
        e16 = sf__flow_add(&fb, SF_FLOW_CONV, "enc16", 0, -1, -1, 64, 1, 0);
    }
    x = sf__flow_add(&fb, SF_FLOW_POOL, "pool16", e16, -1, -1, 0, 0, 0);
    e8 = sf__flow_add(&fb, SF_FLOW_CONV, "enc8", x, -1, -1, 128, 1, 0);
    x = sf__flow_add(&fb, SF_FLOW_POOL, "pool8", e8, -1, -1, 0, 0, 0);
    /* fully connected part */
    shape = sf__flow_add(&fb, SF_FLOW_LINEAR, "fc_shape", x, -1, -1, 1536, 1, 0);
    intent = sf__flow_add(&fb, SF_FLOW_LINEAR, "fc_intent", 1, -1, -1, 512, 1, 0);
    x = sf__flow_add(&fb, SF_FLOW_CONCAT, "fc_cat", shape, intent, -1, 0, 0, 0);
    x = sf__flow_add(&fb, SF_FLOW_LINEAR, "fc1", x, -1, -1, 2048, 1, 0);
    x = sf__flow_add(&fb, SF_FLOW_LINEAR, "fc2", x, -1, -1, 2048, 1, 0);
    x = sf__flow_add(&fb, SF_FLOW_LINEAR, "fc3", x, -1, -1, 8192, 1, 0);
    x = sf__flow_add(&fb, SF_FLOW_RESHAPE, "x4", x, -1, -1, 0, 0, 0);
    /* decoder */
    if (!two) {
        x = sf__flow_add(&fb, SF_FLOW_UPCONV, "dec8", x, -1, -1, 64, 1, 0);
        if (big) x = sf__flow_add(&fb, SF_FLOW_UPCONV, "dec16", x, -1, -1, 32, 1, 0);
        sf__flow_add(&fb, SF_FLOW_UPCONV, "out", x, -1, -1, net->out_channels, 0, SF_FLOW_ROLE_OUTPUT);
        return;
    }
    x = sf__flow_add(&fb, SF_FLOW_UPCONV, "dec8", x, -1, -1, 128, 1, 0);
    c = sf__flow_add(&fb, SF_FLOW_CONCAT, "cat8", x, e8, -1, 0, 0, 0);
    p8 = sf__flow_add(&fb, SF_FLOW_CONV, "pred8", c, -1, -1, 3, 0, SF_FLOW_ROLE_P8);
    x = sf__flow_add(&fb, SF_FLOW_UPCONV, "dec16", c, -1, -1, 64, 1, 0);
    p8 = sf__flow_add(&fb, SF_FLOW_UNPOOL, "up_pred8", p8, -1, -1, 0, 0, 0);
    c = sf__flow_add(&fb, SF_FLOW_CONCAT, "cat16", x, e16, p8, 0, 0, 0);
    if (!big) {
        sf__flow_add(&fb, SF_FLOW_CONV, "out", c, -1, -1, net->out_channels, 0, SF_FLOW_ROLE_OUTPUT);
        return;
    }
    p16 = sf__flow_add(&fb, SF_FLOW_CONV, "pred16", c, -1, -1, 3, 0, SF_FLOW_ROLE_P16);
    x = sf__flow_add(&fb, SF_FLOW_UPCONV, "dec32", c, -1, -1, 32, 1, 0);
    p16 = sf__flow_add(&fb, SF_FLOW_UNPOOL, "up_pred16", p16, -1, -1, 0, 0, 0);
    c = sf__flow_add(&fb, SF_FLOW_CONCAT, "cat32", x, e32, p16, 0, 0, 0);
    sf__flow_add(&fb, SF_FLOW_CONV, "out", c, -1, -1, net->out_channels, 0, SF_FLOW_ROLE_OUTPUT);
}

SFDEF size_t sf_flow_layer_num_params(const sf_flow_layer *l)
{
    size_t c = (size_t)l->channels, n;
    if (l->kind == SF_FLOW_CONV || l->kind == SF_FLOW_UPCONV) n = c * (size_t)l->in_channels * 125 + c;
    else if (l->kind == SF_FLOW_LINEAR) n = c * (size_t)l->in_channels + c;
    else return 0;
    return n + (l->bn_act ? 2 * c : 0);
}

SFDEF size_t sf_flownet_num_params(const sf_flownet *net)
{
    size_t n = 0;
    int i;
    for (i = 0; i < net->n_layers; i++) n += sf_flow_layer_num_params(&net->layers[i]);
    return n;
}

SFDEF sf_result sf_flownet_layout(sf_context *ctx, sf_flownet *net, sf_flow_arch arch)
{
    memset(net, 0, sizeof *net);
    if ((int)arch < 0 || arch >= SF_FLOW_ARCH_COUNT) return sf_error(ctx, SF_ERR_INVALID, "unknown flow network architecture %d", (int)arch);
    net->arch = arch;
    net->res = arch == SF_FLOW_F1_16 || arch == SF_FLOW_F2_16 ? 16 : 32;
    net->n_intentions = 5;
    net->out_channels = arch == SF_FLOW_S1_32 || arch == SF_FLOW_S2_32 ? 1 : 3;
    net->bn_momentum = 0.1f;
    net->leaky_slope = 0.2f;
    sf__flow_layers(net);
    return SF_OK;
}

/* The tensors of one layer in the order they are made: weight, bias, then for BatchNorm gamma,
   beta (trained) and the running mean and variance (buffers). One list serves the network's
   construction and a model file's validation. */
typedef struct sf__flow_pspec { const char *suffix; int ndim, shape[5], buffer; } sf__flow_pspec;
static int sf__flow_layer_specs(const sf_flow_layer *l, sf__flow_pspec spec[6])
{
    static const char bn[4][20] = {"_bn.weight", "_bn.bias", "_bn.running_mean", "_bn.running_var"};   /* char arrays: read-only data, no relocated pointers */
    int n, k, c = l->channels;
    if (l->kind == SF_FLOW_CONV || l->kind == SF_FLOW_UPCONV) {
        spec[0].ndim = 5; spec[0].shape[0] = c; spec[0].shape[1] = l->in_channels; spec[0].shape[2] = spec[0].shape[3] = spec[0].shape[4] = 5;
    } else if (l->kind == SF_FLOW_LINEAR) {
        spec[0].ndim = 2; spec[0].shape[0] = c; spec[0].shape[1] = l->in_channels;
    } else return 0;
    spec[0].suffix = ".weight"; spec[0].buffer = 0;
    spec[1].suffix = ".bias"; spec[1].ndim = 1; spec[1].shape[0] = c; spec[1].buffer = 0;
    n = 2;
    if (l->bn_act)
        for (k = 0; k < 4; k++, n++) { spec[n].suffix = bn[k]; spec[n].ndim = 1; spec[n].shape[0] = c; spec[n].buffer = k >= 2; }
    return n;
}

SFDEF sf_result sf_flownet_init(sf_context *ctx, sf_flownet *net, sf_flow_arch arch, const sf_flownet_options *opts)
{
    sf_flownet_options o;
    sf_rng rng;
    int i, k;
    if (sf_flownet_layout(ctx, net, arch) != SF_OK) return ctx->result;
    memset(&o, 0, sizeof o);
    if (opts) o = *opts;
    if (o.init_variance <= 0.0f) o.init_variance = 0.015f;
    if (o.bn_momentum > 0.0f) net->bn_momentum = o.bn_momentum;
    if (o.leaky_slope > 0.0f) net->leaky_slope = o.leaky_slope;
    sf_rng_seed(&rng, o.seed, 0x666c6f77u /* "flow" */);
    for (i = 0; i < net->n_layers; i++) {
        sf_flow_layer *l = &net->layers[i];
        sf__flow_pspec spec[6];
        sf_tensor *t[6];
        int n = sf__flow_layer_specs(l, spec);
        for (k = 0; k < n; k++) {
            char name[48];
            snprintf(name, sizeof name, "%s%s", l->name, spec[k].suffix);
            /* statistics are not trained: made without gradients; inference: none at all */
            t[k] = sf__params_add(ctx, spec[k].buffer ? &net->buffers : &net->params, name, spec[k].ndim, spec[k].shape,
                                  !spec[k].buffer && !o.inference);
            if (!t[k]) { sf_flownet_free(net); return ctx->result; }
        }
        if (n == 0) continue;
        l->w = t[0]; l->b = t[1];
        if (o.inference) {}
        else if (o.he_init) sf_init_he_normal(l->w, &rng);
        else sf_init_normal(l->w, &rng, 0.0f, sqrtf(o.init_variance));
        if (o.zero_output && l->role != SF_FLOW_ROLE_NONE) sf_init_constant(l->w, 0.0f);
        if (n == 6) {
            l->gamma = t[2]; l->beta = t[3]; l->running_mean = t[4]; l->running_var = t[5];
            sf_init_constant(l->gamma, 1.0f);
            sf_init_constant(l->running_var, 1.0f);
        }
    }
    return SF_OK;
}

SFDEF sf_result sf_flownet_state(sf_context *ctx, const sf_flownet *net, sf_params *view)
{
    int n = net->params.count + net->buffers.count;
    memset(view, 0, sizeof *view);
    view->names = (char **)sf__alloc(ctx, (size_t)(n ? n : 1), sizeof(char *));
    view->tensors = (sf_tensor **)sf__alloc(ctx, (size_t)(n ? n : 1), sizeof(sf_tensor *));
    if (!view->names || !view->tensors) { sf_flownet_state_release(view); return SF_ERR_NOMEM; }
    memcpy(view->names, net->params.names, sizeof(char *) * (size_t)net->params.count);
    memcpy(view->tensors, net->params.tensors, sizeof(sf_tensor *) * (size_t)net->params.count);
    memcpy(view->names + net->params.count, net->buffers.names, sizeof(char *) * (size_t)net->buffers.count);
    memcpy(view->tensors + net->params.count, net->buffers.tensors, sizeof(sf_tensor *) * (size_t)net->buffers.count);
    view->count = view->cap = n;
    return SF_OK;
}

SFDEF void sf_flownet_state_release(sf_params *view)
{
    SF_FREE(view->names);
    SF_FREE(view->tensors);
    memset(view, 0, sizeof *view);
}

SFDEF void sf_flownet_free(sf_flownet *net)
{
    sf_params_free(&net->params);
    sf_params_free(&net->buffers);
    memset(net, 0, sizeof *net);
}

SFDEF sf_result sf_flownet_forward(sf_tape *t, sf_flownet *net, sf_tensor *voxels, sf_tensor *intentions,
                                   int training, sf_flownet_output *out)
{
    sf_tensor *slot[SF_FLOW_MAX_LAYERS + 2];
    int i, n, r = net->res;
    char sv[64], si[64];
    memset(out, 0, sizeof *out);
    if (!voxels || !intentions) return sf_error(t->ctx, SF_ERR_INVALID, "sf_flownet_forward: NULL input");
    n = voxels->ndim == 5 ? voxels->shape[0] : 0;
    if (voxels->ndim != 5 || voxels->shape[1] != 1 || voxels->shape[2] != r || voxels->shape[3] != r || voxels->shape[4] != r ||
        intentions->ndim != 2 || intentions->shape[0] != n || intentions->shape[1] != net->n_intentions || n < 1)
        return sf_error(t->ctx, SF_ERR_SHAPE, "sf_flownet_forward: %s needs voxels (N, 1, %d, %d, %d) and intentions (N, %d); got %s and %s",
                        sf_flow_arch_name(net->arch), r, r, r, net->n_intentions, sf_tensor_shape_str(voxels, sv, sizeof sv),
                        sf_tensor_shape_str(intentions, si, sizeof si));
    slot[0] = voxels;
    slot[1] = intentions;
    for (i = 0; i < net->n_layers; i++) {
        const sf_flow_layer *l = &net->layers[i];
        sf_tensor *x = slot[l->in[0]], *y = NULL;
        switch (l->kind) {
        case SF_FLOW_CONV: y = sf_conv3d(t, x, l->w, l->b); break;
        case SF_FLOW_UPCONV: y = sf_upconv3d(t, x, l->w, l->b); break;
        case SF_FLOW_POOL: y = sf_max_pool3d(t, x); break;
        case SF_FLOW_UNPOOL: y = sf_unpool3d(t, x); break;
        case SF_FLOW_LINEAR: {
            int s2[2];
            s2[0] = n; s2[1] = l->in_channels;
            y = sf_linear(t, x && x->ndim != 2 ? sf_reshape(t, x, 2, s2) : x, l->w, l->b);
            break;
        }
        case SF_FLOW_CONCAT: {
            sf_tensor *xs[3];
            xs[0] = slot[l->in[0]]; xs[1] = slot[l->in[1]]; xs[2] = l->n_in > 2 ? slot[l->in[2]] : NULL;
            y = xs[0] && xs[1] && (l->n_in < 3 || xs[2]) ? sf_concat(t, xs, l->n_in, 1) : NULL;
            break;
        }
        case SF_FLOW_RESHAPE: {
            int s5[5];
            s5[0] = n; s5[1] = l->channels; s5[2] = s5[3] = s5[4] = l->res;
            y = sf_reshape(t, x, 5, s5);
            break;
        }
        }
        if (l->bn_act && y) {
            sf_batchnorm_options bo;
            memset(&bo, 0, sizeof bo);
            bo.training = training && (l->kind != SF_FLOW_LINEAR || n > 1);
            bo.momentum = net->bn_momentum;
            bo.leaky_relu = 1;
            bo.negative_slope = net->leaky_slope;
            y = sf_batchnorm(t, y, l->gamma, l->beta, l->running_mean, l->running_var, &bo);
        }
        if (!y) return t->error ? t->error : SF_ERR_INVALID;
        slot[l->out] = y;
        if (l->role == SF_FLOW_ROLE_OUTPUT) out->out = y;
        else if (l->role == SF_FLOW_ROLE_P8) out->p8 = y;
        else if (l->role == SF_FLOW_ROLE_P16) out->p16 = y;
    }
    return SF_OK;
}

/* target averaged over f^3 blocks: (N, C, R, R, R) -> (N, C, R/f, R/f, R/f), no gradient */
static sf_tensor *sf__flow_downsample(sf_tape *t, sf_tensor *x, int f)
{
    int s[5], d, h, w, a, b, c;
    size_t nc, i;
    sf_tensor *y;
    s[0] = x->shape[0]; s[1] = x->shape[1];
    for (a = 2; a < 5; a++) s[a] = x->shape[a] / f;
    y = sf_tape_zeros(t, 5, s);
    if (!y) return NULL;
    nc = (size_t)s[0] * s[1];
    for (i = 0; i < nc; i++)
        for (d = 0; d < s[2]; d++)
            for (h = 0; h < s[3]; h++)
                for (w = 0; w < s[4]; w++) {
                    double sum = 0.0;
                    for (a = 0; a < f; a++)
                        for (b = 0; b < f; b++)
                            for (c = 0; c < f; c++)
                                sum += x->data[((i * x->shape[2] + (size_t)(d * f + a)) * x->shape[3] + (size_t)(h * f + b)) * x->shape[4] + (size_t)(w * f + c)];
                    y->data[((i * s[2] + (size_t)d) * s[3] + (size_t)h) * s[4] + (size_t)w] = (float)(sum / (double)(f * f * f));
                }
    return y;
}

SFDEF sf_tensor *sf_flownet_loss(sf_tape *t, const sf_flownet *net, const sf_flownet_output *out, sf_tensor *target)
{
    sf_tensor *loss;
    if (!out || !out->out || !target) return NULL;
    if (!sf_tensor_same_shape(out->out, target)) {
        char a[64], b[64];
        return (sf_tensor *)sf__fail(t, SF_ERR_SHAPE, "sf_flownet_loss: target %s does not match the output %s",
                                     sf_tensor_shape_str(target, a, sizeof a), sf_tensor_shape_str(out->out, b, sizeof b));
    }
    if (net->out_channels == 1) return sf_bce_with_logits(t, out->out, target);
    loss = sf_mse(t, out->out, target);
    if (out->p16) loss = sf_add(t, loss, sf_mse(t, out->p16, sf__flow_downsample(t, target, net->res / 16)));
    if (out->p8) loss = sf_add(t, loss, sf_mse(t, out->p8, sf__flow_downsample(t, target, net->res / 8)));
    return loss;
}

#endif /* SF_NO_FLOW */

/* ============================================================================================== */
/* === training ================================================================================= */
/* ============================================================================================== */
#ifndef SF_NO_TRAINING
#include <time.h>

SFDEF void sf_train_metric(sf_train_metrics *m, const char *name, double value)
{
    int i;
    for (i = 0; i < m->n; i++)
        if (strcmp(m->names[i], name) == 0) { m->values[i] = value; return; }
    if (m->n >= SF_TRAIN_MAX_METRICS) return;
    m->names[m->n] = name;
    m->values[m->n] = value;
    m->n++;
}

SFDEF const char *sf_train_stop_name(sf_train_stop s)
{
    switch (s) {
    case SF_TRAIN_RUNNING: return "running";
    case SF_TRAIN_STOP_STEPS: return "steps";
    case SF_TRAIN_STOP_EPOCHS: return "epochs";
    case SF_TRAIN_STOP_TIME: return "time";
    case SF_TRAIN_STOP_EARLY: return "early";
    case SF_TRAIN_STOP_REQUESTED: return "requested";
    }
    return "unknown";
}

/* Monotonic seconds: clock_gettime where the compilation unit has POSIX, C11's timespec_get,
   else time() (whole seconds; pass opts.clock for better). */
static double sf__train_clock_default(void)
{
#if defined(CLOCK_MONOTONIC) && !defined(_WIN32)
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;
#elif defined(TIME_UTC)
    struct timespec ts;
    timespec_get(&ts, TIME_UTC);
    return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;
#else
    return (double)time(NULL);
#endif
}

static double sf__train_now(const sf_trainer *tr)
{
    return tr->opts.clock ? tr->opts.clock(tr->opts.user) : sf__train_clock_default();
}

/* splitmix64 finalizer: well-mixed seeds from (run seed, step, shard) */
SFDEF void sf_train_permutation(uint64_t seed, int epoch, int n, int32_t *perm)
{
    sf_rng rng;
    int i;
    sf_rng_seed(&rng, sf__mix64(seed), (uint64_t)(uint32_t)epoch);
    for (i = 0; i < n; i++) perm[i] = i;
    for (i = n - 1; i > 0; i--) {
        int j = (int)sf_rng_below(&rng, (uint32_t)i + 1);
        int32_t tmp = perm[i];
        perm[i] = perm[j];
        perm[j] = tmp;
    }
}

static int sf__train_replicas(const sf_trainer *tr)
{
    return tr->ctx->allreduce && tr->ctx->n_replicas > 1 ? tr->ctx->n_replicas : 1;
}

static sf_result sf__train_allreduce(sf_trainer *tr, float *data, size_t n, const char *what)
{
    if (sf__train_replicas(tr) == 1 || n == 0) return SF_OK;
    if (tr->ctx->allreduce(tr->ctx->allreduce_user, data, n) != 0)
        return sf_error(tr->ctx, SF_ERR_IO, "training: step %lld: the allreduce of the %s failed", (long long)tr->step + 1, what);
    return SF_OK;
}

/* --- checkpoints of the whole run ------------------------------------------------------------ */
#define SF__TRAIN_META 7
SFDEF sf_result sf_trainer_save_to_func(sf_trainer *tr, sf_write_fn fn, void *user)
{
    const sf_trainer_options *o = &tr->opts;
    char vals[SF__TRAIN_META][48];
    const char *keys[SF__TRAIN_META] = {"trainer.step", "trainer.seed", "trainer.steps_per_epoch", "trainer.best_val",
                                        "trainer.best_step", "trainer.bad_evals", "trainer.elapsed"};
    const char **kv;
    int i, n = 0;
    sf_result r;
    kv = (const char **)sf__alloc(tr->ctx, 2 * ((size_t)o->n_meta + SF__TRAIN_META), sizeof(char *));
    if (!kv) return SF_ERR_NOMEM;
    snprintf(vals[0], sizeof vals[0], "%lld", (long long)tr->step);
    snprintf(vals[1], sizeof vals[1], "%llu", (unsigned long long)o->seed);
    snprintf(vals[2], sizeof vals[2], "%d", o->steps_per_epoch);
    if (isinf(tr->best_val)) snprintf(vals[3], sizeof vals[3], "inf");
    else snprintf(vals[3], sizeof vals[3], "%.17g", tr->best_val);   /* 17 digits: the same double back */
    snprintf(vals[4], sizeof vals[4], "%lld", (long long)tr->best_step);
    snprintf(vals[5], sizeof vals[5], "%d", tr->bad_evals);
    snprintf(vals[6], sizeof vals[6], "%.17g", tr->elapsed);
    for (i = 0; i < o->n_meta; i++) { kv[2 * n] = o->meta[2 * i]; kv[2 * n + 1] = o->meta[2 * i + 1]; n++; }
    for (i = 0; i < SF__TRAIN_META; i++) { kv[2 * n] = keys[i]; kv[2 * n + 1] = vals[i]; n++; }
    r = sf_checkpoint_save_to_func(tr->ctx, fn, user, &tr->state, &tr->opt, kv, n);
    SF_FREE((void *)kv);
    return r;
}

static int sf__parse_i64(const char *s, long long lo, long long *out)
{
    char *end;
    long long v;
    if (!s || !*s) return 0;
    v = strtoll(s, &end, 10);
    if (*end || v < lo) return 0;
    *out = v;
    return 1;
}

SFDEF sf_result sf_trainer_load_memory(sf_trainer *tr, const void *data, size_t size, const char *name)
{
    sf_context *ctx = tr->ctx;
    sf_safetensors st;
    const char *v;
    long long step = 0, spe = 0, best_step = 0, bad = 0, ostep = 0;
    unsigned long long seed = 0;
    double best = 0.0, elapsed = 0.0;
    char *end;
    sf_result r;
    if (!name) name = "checkpoint";
    r = sf_safetensors_parse(ctx, data, size, &st);
    if (r != SF_OK) {
        char msg[sizeof ctx->message];
        memcpy(msg, ctx->message, sizeof msg);
        return sf_error(ctx, r, "%s: %s", name, msg);
    }
    /* everything is checked before anything changes */
    if (!sf__parse_i64(sf_safetensors_meta(&st, "trainer.step"), 0, &step))
        r = sf_error(ctx, SF_ERR_FORMAT, "%s: not a training checkpoint (no valid trainer.step)", name);
    else if (!sf__parse_i64(sf_safetensors_meta(&st, "trainer.steps_per_epoch"), 1, &spe) || spe != tr->opts.steps_per_epoch)
        r = sf_error(ctx, SF_ERR_INVALID, "%s: trained with %s steps per epoch, this run has %d", name,
                     sf_safetensors_meta(&st, "trainer.steps_per_epoch") ? sf_safetensors_meta(&st, "trainer.steps_per_epoch") : "?",
                     tr->opts.steps_per_epoch);
    else if (!(v = sf_safetensors_meta(&st, "trainer.seed")) || (seed = strtoull(v, &end, 10), *end) || seed != tr->opts.seed)
        r = sf_error(ctx, SF_ERR_INVALID, "%s: trained with seed %s, this run has %llu (a resumed run must replay the same batches)",
                     name, v ? v : "?", (unsigned long long)tr->opts.seed);
    else if (!sf__parse_i64(sf_safetensors_meta(&st, "trainer.best_step"), -1, &best_step) ||
             !sf__parse_i64(sf_safetensors_meta(&st, "trainer.bad_evals"), 0, &bad) || bad > INT_MAX ||
             !(v = sf_safetensors_meta(&st, "trainer.best_val")) || (best = strtod(v, &end), *end) ||
             !(v = sf_safetensors_meta(&st, "trainer.elapsed")) || (elapsed = strtod(v, &end), *end) || !(elapsed >= 0.0))
        r = sf_error(ctx, SF_ERR_FORMAT, "%s: bad trainer metadata (best_val, best_step, bad_evals or elapsed)", name);
    else if (!sf__parse_i64(sf_safetensors_meta(&st, "optim.step"), 0, &ostep) || ostep != step)
        r = sf_error(ctx, SF_ERR_FORMAT, "%s: the optimizer's step (%s) is not the trainer's (%lld)", name,
                     sf_safetensors_meta(&st, "optim.step") ? sf_safetensors_meta(&st, "optim.step") : "missing", step);
    else if (st.n_tensors != tr->state.count + tr->opt.state.count)
        r = sf_error(ctx, SF_ERR_SHAPE, "%s: holds %d tensors, this model and its optimizer have %d (another model?)", name,
                     st.n_tensors, tr->state.count + tr->opt.state.count);
    sf_safetensors_free(&st);
    if (r != SF_OK) return r;
    r = sf_checkpoint_load_memory(ctx, data, size, &tr->state, &tr->opt);
    if (r != SF_OK) {
        char msg[sizeof ctx->message];
        memcpy(msg, ctx->message, sizeof msg);
        return sf_error(ctx, r, "%s: %s", name, msg);
    }
    tr->step = step;
    tr->best_val = best;
    tr->best_step = best_step;
    tr->bad_evals = (int)bad;
    tr->elapsed = elapsed;
    return SF_OK;
}

#ifndef SF_NO_STDIO
static sf_result sf__produce_trainer(sf_context *ctx, sf_write_fn fn, void *fn_user, void *user)
{
    (void)ctx;
    return sf_trainer_save_to_func((sf_trainer *)user, fn, fn_user);
}

SFDEF sf_result sf_trainer_save(sf_trainer *tr, const char *path)
{
    return sf_write_file_atomic(tr->ctx, path, sf__produce_trainer, tr);
}
#endif

static sf_result sf__trainer_save_if(sf_trainer *tr, const char *path)
{
#ifndef SF_NO_STDIO
    if (path && tr->ctx->replica == 0) return sf_trainer_save(tr, path);
#else
    (void)tr; (void)path;
#endif
    return SF_OK;
}

/* --- init ------------------------------------------------------------------------------------ */
SFDEF sf_result sf_trainer_init(sf_context *ctx, sf_trainer *tr, const sf_trainer_options *opts)
{
    const sf_trainer_options *o = opts;
    int i, R, n_reduce;
    sf_result r;
    memset(tr, 0, sizeof *tr);
    tr->ctx = ctx;
    tr->best_val = INFINITY;
    tr->best_step = -1;
    if (!o) return sf_error(ctx, SF_ERR_INVALID, "sf_trainer_init: no options");
    if (!o->params || o->params->count == 0) return sf_error(ctx, SF_ERR_INVALID, "sf_trainer_init: no parameters to train");
    if (!o->batch) return sf_error(ctx, SF_ERR_INVALID, "sf_trainer_init: no batch source (opts.batch)");
    if (!o->loss) return sf_error(ctx, SF_ERR_INVALID, "sf_trainer_init: no loss (opts.loss)");
    if (o->steps_per_epoch <= 0) return sf_error(ctx, SF_ERR_INVALID, "sf_trainer_init: steps_per_epoch must be positive (%d)", o->steps_per_epoch);
    if (o->max_epochs < 0 || o->max_steps < 0 || !(o->max_minutes >= 0.0))
        return sf_error(ctx, SF_ERR_INVALID, "sf_trainer_init: a negative budget");
    if (o->max_epochs == 0 && o->max_steps == 0 && o->max_minutes == 0.0)
        return sf_error(ctx, SF_ERR_INVALID, "sf_trainer_init: no budget (set max_epochs, max_steps or max_minutes)");
    if (o->accumulate < 0 || o->batch_size < 0 || o->val_every < 0 || o->patience < 0 || o->checkpoint_every < 0 || o->log_every < 0)
        return sf_error(ctx, SF_ERR_INVALID, "sf_trainer_init: a negative count in the options");
    if (!(o->clip_norm >= 0.0f)) return sf_error(ctx, SF_ERR_INVALID, "sf_trainer_init: clip_norm must be >= 0");
    if (o->n_meta < 0 || (o->n_meta && !o->meta)) return sf_error(ctx, SF_ERR_INVALID, "sf_trainer_init: bad metadata");
    if (ctx->allreduce && ctx->n_replicas > 1 && (ctx->replica < 0 || ctx->replica >= ctx->n_replicas))
        return sf_error(ctx, SF_ERR_INVALID, "sf_trainer_init: replica %d of %d", ctx->replica, ctx->n_replicas);
    if (o->checkpoint_path && o->best_path && strcmp(o->checkpoint_path, o->best_path) == 0)
        return sf_error(ctx, SF_ERR_INVALID, "sf_trainer_init: the last and the best checkpoint need two paths");
    tr->opts = *o;
    if (tr->opts.accumulate == 0) tr->opts.accumulate = 1;
    if (tr->opts.batch_size == 0) tr->opts.batch_size = 1;
    if (tr->opts.log_every == 0) tr->opts.log_every = 1;
    /* the checkpoint view: params, then buffers */
    for (i = 0; i < o->params->count + (o->buffers ? o->buffers->count : 0); i++) {
        const sf_params *src = i < o->params->count ? o->params : o->buffers;
        int k = i < o->params->count ? i : i - o->params->count;
        if (tr->state.count == tr->state.cap) {
            int cap = tr->state.cap ? 2 * tr->state.cap : 64;
            char **nn = (char **)SF_REALLOC(tr->state.names, sizeof(char *) * (size_t)cap);
            sf_tensor **nt;
            if (!nn) { sf_trainer_release(tr); return sf_error(ctx, SF_ERR_NOMEM, "sf_trainer_init: out of memory"); }
            tr->state.names = nn;
            nt = (sf_tensor **)SF_REALLOC(tr->state.tensors, sizeof(sf_tensor *) * (size_t)cap);
            if (!nt) { sf_trainer_release(tr); return sf_error(ctx, SF_ERR_NOMEM, "sf_trainer_init: out of memory"); }
            tr->state.tensors = nt;
            tr->state.cap = cap;
        }
        tr->state.names[tr->state.count] = src->names[k];
        tr->state.tensors[tr->state.count] = src->tensors[k];
        tr->state.count++;
    }
    r = tr->opts.optimizer == SF_OPTIM_SGD ? sf_optimizer_init_sgd(ctx, &tr->opt, o->params, &o->sgd)
                                           : sf_optimizer_init_adam(ctx, &tr->opt, o->params, &o->adam);
    if (r != SF_OK) { sf_trainer_release(tr); return r; }
    if (tr->opts.optimizer == 0) tr->opts.optimizer = SF_OPTIM_ADAM;
    sf_tape_init(&tr->tape, ctx);
    if (tr->opts.accumulate > 1) {
        tr->acc = (float **)sf__alloc(ctx, (size_t)o->params->count, sizeof(float *));
        if (!tr->acc) { sf_trainer_release(tr); return SF_ERR_NOMEM; }
        memset(tr->acc, 0, sizeof(float *) * (size_t)o->params->count);
        for (i = 0; i < o->params->count; i++) {
            tr->acc[i] = (float *)sf__alloc(ctx, o->params->tensors[i]->size, sizeof(float));
            if (!tr->acc[i]) { sf_trainer_release(tr); return SF_ERR_NOMEM; }
        }
    }
    n_reduce = 2 * SF_TRAIN_MAX_METRICS + 4;
    tr->reduce = (float *)sf__alloc(ctx, (size_t)n_reduce, sizeof(float));
    if (!tr->reduce) { sf_trainer_release(tr); return SF_ERR_NOMEM; }
#ifndef SF_NO_STDIO
    if (o->resume && o->checkpoint_path) {
        FILE *f = fopen(o->checkpoint_path, "rb");
        if (f) {
            unsigned char *buf;
            size_t size;
            fclose(f);
            r = sf_read_file(ctx, o->checkpoint_path, &buf, &size);
            if (r == SF_OK) { r = sf_trainer_load_memory(tr, buf, size, o->checkpoint_path); SF_FREE(buf); }
            if (r != SF_OK) { sf_trainer_release(tr); return r; }
            tr->resumed = 1;
        }
    }
#endif
    /* replicas start from replica 0's values: the others add -0.0, the exact identity of IEEE
       addition (+0.0 would turn a -0.0 into +0.0) */
    R = sf__train_replicas(tr);
    for (i = 0; R > 1 && i < tr->state.count; i++) {
        sf_tensor *p = tr->state.tensors[i];
        size_t j;
        if (ctx->replica != 0) for (j = 0; j < p->size; j++) p->data[j] = -0.0f;
        if (ctx->allreduce(ctx->allreduce_user, p->data, p->size) != 0) {
            sf_trainer_release(tr);
            return sf_error(ctx, SF_ERR_IO, "sf_trainer_init: the allreduce that starts the replicas alike failed");
        }
    }
    return SF_OK;
}

SFDEF void sf_trainer_release(sf_trainer *tr)
{
    int i;
    if (tr->acc && tr->opts.params)
        for (i = 0; i < tr->opts.params->count; i++) SF_FREE(tr->acc[i]);
    SF_FREE(tr->acc);
    SF_FREE(tr->reduce);
    SF_FREE(tr->state.names);       /* the view only: the names and tensors are the caller's */
    SF_FREE(tr->state.tensors);
    if (tr->opt.params) sf_optimizer_release(&tr->opt);
    if (tr->tape.ctx) sf_tape_release(&tr->tape);
    memset(tr, 0, sizeof *tr);
}

/* --- the loop -------------------------------------------------------------------------------- */
typedef struct sf__jsonl { char buf[1024]; size_t n; } sf__jsonl;
static void sf__jsonl_add(sf__jsonl *j, const char *fmt, ...)
#if defined(__GNUC__) || defined(__clang__)
    __attribute__((format(printf, 2, 3)))
#endif
    ;
static void sf__jsonl_add(sf__jsonl *j, const char *fmt, ...)
{
    va_list ap;
    int w;
    if (j->n >= sizeof j->buf) return;
    va_start(ap, fmt);
    w = vsnprintf(j->buf + j->n, sizeof j->buf - j->n, fmt, ap);
    va_end(ap);
    if (w > 0) j->n += (size_t)w < sizeof j->buf - j->n ? (size_t)w : sizeof j->buf - j->n - 1;
}
/* JSON has no NaN or infinity: those become null */
static void sf__jsonl_num(sf__jsonl *j, const char *key, double v)
{
    if (isfinite(v)) sf__jsonl_add(j, ",\"%s\":%.9g", key, v);
    else sf__jsonl_add(j, ",\"%s\":null", key);
}
static void sf__jsonl_metrics(sf__jsonl *j, const sf_train_metrics *m, const char *prefix)
{
    int i;
    for (i = 0; i < m->n; i++) {
        char key[96];
        const char *s = m->names[i];
        size_t k = 0;
        k = (size_t)snprintf(key, sizeof key, "%s", prefix);
        for (; *s && k + 1 < sizeof key; s++)           /* keys stay plain: no quotes or controls */
            key[k++] = (*s == '"' || *s == '\\' || (unsigned char)*s < 0x20) ? '_' : *s;
        key[k] = 0;
        sf__jsonl_num(j, key, m->values[i]);
    }
}
static sf_result sf__jsonl_emit(sf_trainer *tr, sf__jsonl *j)
{
    sf__jsonl_add(j, "}\n");
    if (tr->opts.log && tr->ctx->replica == 0 && tr->opts.log(tr->opts.log_user, j->buf, j->n) != 0)
        return sf_error(tr->ctx, SF_ERR_IO, "training: step %lld: writing the log failed", (long long)tr->step);
    return SF_OK;
}

static int64_t sf__train_total_steps(const sf_trainer *tr)
{
    int64_t total = -1, e = (int64_t)tr->opts.max_epochs * tr->opts.steps_per_epoch;
    if (tr->opts.max_steps > 0) total = tr->opts.max_steps;
    if (tr->opts.max_epochs > 0 && (total < 0 || e < total)) total = e;
    return total;
}

/* One validation: every replica evaluates its share, the results are averaged. */
static sf_result sf__train_validate(sf_trainer *tr, sf_train_progress *pr, int *stop_early)
{
    sf_context *ctx = tr->ctx;
    sf_train_metrics m;
    sf_train_batch b;
    double val = 0.0;
    int R = sf__train_replicas(tr), i;
    sf_result r;
    sf__jsonl j;
    memset(&m, 0, sizeof m);
    memset(&b, 0, sizeof b);
    b.step = tr->step;
    b.epoch = (int)((tr->step - 1) / tr->opts.steps_per_epoch);
    b.index = (int)((tr->step - 1) % tr->opts.steps_per_epoch);
    b.shard = R > 1 ? ctx->replica : 0;
    b.n_shards = R;
    b.seed = sf__mix64(tr->opts.seed ^ sf__mix64((uint64_t)tr->step ^ 0x76616cull));
    sf_tape_reset(&tr->tape);
    tr->tape.no_grad = 1;
    r = tr->opts.validate(tr->opts.user, &tr->tape, &b, &val, &m);
    tr->tape.no_grad = 0;
    sf_tape_reset(&tr->tape);
    if (r != SF_OK) {
        char msg[sizeof ctx->message];
        memcpy(msg, ctx->message, sizeof msg);
        return sf_error(ctx, r, "training: validation after step %lld: %s", (long long)tr->step, msg);
    }
    if (R > 1) {
        tr->reduce[0] = (float)val;
        for (i = 0; i < m.n; i++) tr->reduce[1 + i] = (float)m.values[i];
        if ((r = sf__train_allreduce(tr, tr->reduce, (size_t)(1 + m.n), "validation")) != SF_OK) return r;
        val = (double)tr->reduce[0] / R;
        for (i = 0; i < m.n; i++) m.values[i] = (double)tr->reduce[1 + i] / R;
    }
    if (!isfinite(val))
        return sf_error(ctx, SF_ERR_RANGE, "training: the validation loss after step %lld is %s; the last checkpoint is kept",
                        (long long)tr->step, isnan(val) ? "NaN" : "infinite");
    tr->last_val = val;
    pr->event = SF_TRAIN_EVENT_VALIDATION;
    pr->val_loss = val;
    pr->improved = val < tr->best_val;
    if (pr->improved) {
        tr->best_val = val;
        tr->best_step = tr->step;
        tr->bad_evals = 0;
    } else {
        tr->bad_evals++;
    }
    pr->best_val_loss = tr->best_val;
    pr->metrics = &m;
    j.n = 0;
    sf__jsonl_add(&j, "{\"event\":\"validation\",\"step\":%lld,\"epoch\":%d", (long long)tr->step, pr->epoch);
    sf__jsonl_num(&j, "val_loss", val);
    sf__jsonl_num(&j, "best_val_loss", tr->best_val);
    sf__jsonl_add(&j, ",\"improved\":%s", pr->improved ? "true" : "false");
    sf__jsonl_metrics(&j, &m, "val_");
    sf__jsonl_num(&j, "time", tr->elapsed);
    if ((r = sf__jsonl_emit(tr, &j)) != SF_OK) return r;
    if (pr->improved && (r = sf__trainer_save_if(tr, tr->opts.best_path)) != SF_OK) return r;
    if (tr->opts.patience > 0 && tr->bad_evals >= tr->opts.patience) *stop_early = 1;
    if (tr->opts.progress && ctx->replica == 0 && tr->opts.progress(tr->opts.user, pr)) *stop_early = 2;
    pr->metrics = NULL;
    return SF_OK;
}

SFDEF sf_result sf_trainer_run(sf_trainer *tr)
{
    sf_context *ctx = tr->ctx;
    const sf_trainer_options *o = &tr->opts;
    sf_params *ps = o->params;
    int R = sf__train_replicas(tr), M = o->accumulate, n_shards = R * M, i, m;
    int64_t total = sf__train_total_steps(tr), start_step = tr->step, spe = o->steps_per_epoch;
    double t0 = sf__train_now(tr), elapsed0 = tr->elapsed, base_lr = tr->opt.lr;
    /* stop_requested ends the run at the next boundary (1: time, 2: asked); with replicas only
       the reduced votes set it, so that all stop at the same step. local_request holds this
       replica's own vote (the progress callback, which only replica 0 runs) until then. */
    int stop_requested = 0, local_request = 0, saved_at_step = 0;
    sf_result r = SF_OK;
    if (!ps || !tr->reduce) return sf_error(ctx, SF_ERR_INVALID, "sf_trainer_run: the trainer is not initialized");
    tr->stop_reason = SF_TRAIN_RUNNING;
    for (;;) {
        sf_train_metrics metrics, mm;
        sf_train_progress pr;
        sf_train_batch b;
        double loss_sum = 0.0, norm, now;
        int epoch = (int)(tr->step / spe), stop_early = 0, time_up;
        float lr;
        /* budgets, checked at the step boundary */
        if (o->max_steps > 0 && tr->step >= o->max_steps) { tr->stop_reason = SF_TRAIN_STOP_STEPS; break; }
        if (o->max_epochs > 0 && tr->step >= (int64_t)o->max_epochs * spe) { tr->stop_reason = SF_TRAIN_STOP_EPOCHS; break; }
        if (stop_requested == 1) { tr->stop_reason = SF_TRAIN_STOP_TIME; break; }
        if (stop_requested == 2) { tr->stop_reason = SF_TRAIN_STOP_REQUESTED; break; }
        if (R == 1 && ((o->stop && *o->stop) || local_request)) { tr->stop_reason = SF_TRAIN_STOP_REQUESTED; break; }
        if (R == 1 && o->max_minutes > 0.0 && elapsed0 + (sf__train_now(tr) - t0) >= 60.0 * o->max_minutes) {
            tr->stop_reason = SF_TRAIN_STOP_TIME;
            break;
        }
        lr = o->schedule.n > 0 ? sf_lr_schedule_at(&o->schedule, epoch) : base_lr;
        /* warm-up: step s (from 0) at (s + 1) / warmup of the rate, so that Adam's first steps,
           which move every parameter by about lr whatever its gradient, stay small */
        if (o->warmup_steps > 0 && tr->step < o->warmup_steps) lr *= (float)(tr->step + 1) / (float)o->warmup_steps;
        tr->opt.lr = lr;
        memset(&metrics, 0, sizeof metrics);
        memset(&b, 0, sizeof b);
        b.step = tr->step;
        b.epoch = epoch;
        b.index = (int)(tr->step % spe);
        b.n_shards = n_shards;
        for (m = 0; m < M; m++) {
            sf_tensor *loss;
            b.shard = (R > 1 ? ctx->replica : 0) * M + m;
            b.seed = sf__mix64(o->seed ^ sf__mix64((uint64_t)tr->step * 0x10001ull + (uint64_t)b.shard));
            r = o->batch(o->user, ctx, &b);
            if (r != SF_OK) {
                char msg[sizeof ctx->message];
                memcpy(msg, ctx->message, sizeof msg);
                return sf_error(ctx, r, "training: step %lld: the batch source failed: %s", (long long)tr->step + 1, msg);
            }
            sf_tape_reset(&tr->tape);
            memset(&mm, 0, sizeof mm);
            loss = o->loss(o->user, &tr->tape, &b, &mm);
            if (!loss || tr->tape.error != SF_OK || loss->size != 1) {
                char msg[sizeof ctx->message];
                memcpy(msg, ctx->message, sizeof msg);
                if (loss && loss->size != 1 && tr->tape.error == SF_OK)
                    return sf_error(ctx, SF_ERR_SHAPE, "training: step %lld: the loss has %zu values, not one", (long long)tr->step + 1, loss->size);
                return sf_error(ctx, tr->tape.error != SF_OK ? tr->tape.error : SF_ERR_INVALID, "training: step %lld: the loss failed: %s",
                                (long long)tr->step + 1, msg);
            }
            loss_sum += loss->data[0];
            for (i = 0; i < mm.n; i++) {
                int k;
                for (k = 0; k < metrics.n && strcmp(metrics.names[k], mm.names[i]) != 0; k++) {}
                if (k == metrics.n) sf_train_metric(&metrics, mm.names[i], 0.0);
                if (k < metrics.n) metrics.values[k] += mm.values[i];
            }
            sf_params_clear_grad(ps);
            if ((r = sf_backward(&tr->tape, loss)) != SF_OK) {
                char msg[sizeof ctx->message];
                memcpy(msg, ctx->message, sizeof msg);
                return sf_error(ctx, r, "training: step %lld: backward failed: %s", (long long)tr->step + 1, msg);
            }
            if (M > 1 || R > 1)   /* every parameter needs its buffer: the sums run over all of them */
                for (i = 0; i < ps->count; i++)
                    if (!ps->tensors[i]->grad) sf_tensor_zero_grad(ps->tensors[i]);
            if (M > 1) {
                for (i = 0; i < ps->count; i++) {
                    const float *g = ps->tensors[i]->grad;
                    float *a = tr->acc[i];
                    size_t j, n = ps->tensors[i]->size;
                    if (m == 0) memcpy(a, g, n * sizeof(float));
                    else for (j = 0; j < n; j++) a[j] += g[j];
                    if (m == M - 1) memcpy(ps->tensors[i]->grad, a, n * sizeof(float));
                }
            }
        }
        sf_tape_reset(&tr->tape);
        /* across replicas: gradients, then the loss, the metrics and the stop votes */
        for (i = 0; R > 1 && i < ps->count; i++)
            if ((r = sf__train_allreduce(tr, ps->tensors[i]->grad, ps->tensors[i]->size, "gradients")) != SF_OK) return r;
        now = sf__train_now(tr);
        time_up = o->max_minutes > 0.0 && elapsed0 + (now - t0) >= 60.0 * o->max_minutes;
        if (R > 1) {
            tr->reduce[0] = (float)loss_sum;
            tr->reduce[1] = o->stop && *o->stop ? 1.0f : 0.0f;
            tr->reduce[2] = time_up ? 1.0f : 0.0f;
            tr->reduce[3] = local_request ? 1.0f : 0.0f;
            for (i = 0; i < metrics.n; i++) tr->reduce[4 + i] = (float)metrics.values[i];
            if ((r = sf__train_allreduce(tr, tr->reduce, (size_t)(4 + metrics.n), "loss")) != SF_OK) return r;
            loss_sum = tr->reduce[0];
            for (i = 0; i < metrics.n; i++) metrics.values[i] = tr->reduce[4 + i];
            time_up = tr->reduce[2] > 0.0f;
            if (tr->reduce[1] > 0.0f || tr->reduce[3] > 0.0f) stop_requested = 2;
        }
        if (n_shards > 1) {
            float inv = 1.0f / (float)n_shards;
            for (i = 0; i < ps->count; i++) {
                float *g = ps->tensors[i]->grad;
                size_t j, n = ps->tensors[i]->size;
                if (g) for (j = 0; j < n; j++) g[j] *= inv;
            }
            loss_sum /= n_shards;
            for (i = 0; i < metrics.n; i++) metrics.values[i] /= n_shards;
        }
        if (!isfinite(loss_sum))
            return sf_error(ctx, SF_ERR_RANGE, "training: step %lld: the loss is %s; the run stops and the last checkpoint is kept",
                            (long long)tr->step + 1, isnan(loss_sum) ? "NaN" : "infinite");
        /* with clipping the norm comes first and a bad gradient stops the run before the update;
           without, the optimizer sums the squares as it reads the gradients (a separate pass over
           F1-16's 40M gradients would cost 2-3% of a step), and a bad one is seen just after */
        norm = o->clip_norm > 0.0f ? sf_clip_grad_norm(ps, o->clip_norm) : 0.0;
        if (isfinite(norm)) {
            sf_optimizer_step(&tr->opt);
            if (o->clip_norm <= 0.0f) norm = sqrt(tr->opt.grad_sq);
        }
        if (!isfinite(norm))
            return sf_error(ctx, SF_ERR_RANGE, "training: step %lld: a gradient is %s; the run stops and the last checkpoint is kept%s",
                            (long long)tr->step + 1, isnan(norm) ? "NaN" : "infinite",
                            o->clip_norm > 0.0f ? "" : " (the parameters in memory took the step)");
        if (R > 1 && o->buffers) {
            for (i = 0; i < o->buffers->count; i++) {
                sf_tensor *p = o->buffers->tensors[i];
                size_t j;
                if ((r = sf__train_allreduce(tr, p->data, p->size, "buffers")) != SF_OK) return r;
                for (j = 0; j < p->size; j++) p->data[j] /= (float)R;
            }
        }
        tr->step++;
        now = sf__train_now(tr);
        tr->elapsed = elapsed0 + (now - t0);
        tr->last_loss = loss_sum;
        if (time_up && !stop_requested) stop_requested = 1;
        /* progress and log */
        memset(&pr, 0, sizeof pr);
        pr.event = SF_TRAIN_EVENT_STEP;
        pr.step = tr->step;
        pr.total_steps = total;
        pr.epoch = epoch;
        pr.loss = loss_sum;
        pr.grad_norm = norm;
        pr.lr = lr;
        pr.best_val_loss = tr->best_val;
        pr.elapsed_s = tr->elapsed;
        pr.samples_per_s = now > t0 ? (double)(tr->step - start_step) * o->batch_size * n_shards / (now - t0) : 0.0;
        pr.eta_s = -1.0;
        {
            double rate = now > t0 ? (double)(tr->step - start_step) / (now - t0) : 0.0;
            if (total >= 0 && rate > 0.0) pr.eta_s = (double)(total - tr->step) / rate;
            if (o->max_minutes > 0.0) {
                double left = 60.0 * o->max_minutes - tr->elapsed;
                if (left < 0.0) left = 0.0;
                if (pr.eta_s < 0.0 || left < pr.eta_s) pr.eta_s = left;
            }
        }
        pr.metrics = &metrics;
        if (tr->step % o->log_every == 0 || tr->step == total) {
            sf__jsonl j;
            j.n = 0;
            sf__jsonl_add(&j, "{\"event\":\"step\",\"step\":%lld,\"epoch\":%d", (long long)tr->step, epoch);
            sf__jsonl_num(&j, "loss", loss_sum);
            sf__jsonl_metrics(&j, &metrics, "");
            sf__jsonl_add(&j, ",\"lr\":%.7g", (double)lr);   /* a float as set: 7 digits, not 0.100000001 */
            sf__jsonl_num(&j, "grad_norm", norm);
            sf__jsonl_num(&j, "samples_per_s", pr.samples_per_s);
            sf__jsonl_num(&j, "time", tr->elapsed);
            if ((r = sf__jsonl_emit(tr, &j)) != SF_OK) return r;
        }
        if (o->progress && ctx->replica == 0 && o->progress(o->user, &pr)) local_request = 1;
        saved_at_step = 0;
        if (o->validate && (o->val_every > 0 ? tr->step % o->val_every == 0 : tr->step % spe == 0)) {
            if ((r = sf__train_validate(tr, &pr, &stop_early)) != SF_OK) return r;
            if (stop_early == 2) local_request = 1;
            if ((r = sf__trainer_save_if(tr, o->checkpoint_path)) != SF_OK) return r;
            saved_at_step = 1;
            if (stop_early == 1) { tr->stop_reason = SF_TRAIN_STOP_EARLY; break; }
        }
        if (!saved_at_step && o->checkpoint_every > 0 && tr->step % o->checkpoint_every == 0) {
            if ((r = sf__trainer_save_if(tr, o->checkpoint_path)) != SF_OK) return r;
            saved_at_step = 1;
        }
    }
    if (!saved_at_step && (r = sf__trainer_save_if(tr, o->checkpoint_path)) != SF_OK) return r;
    return SF_OK;
}

#endif /* SF_NO_TRAINING */

/* ============================================================================================== */
/* === datasets ================================================================================= */
/* ============================================================================================== */
#ifndef SF_NO_DATASETS

/* --- procedural shapes: tables ----------------------------------------------------------------
   Every table holds characters and numbers only (no pointers), so it is read-only data. */
static int sf__strieq(const char *a, const char *b)   /* ASCII, case-insensitive */
{
    for (; *a && *b; a++, b++) {
        int x = *a >= 'A' && *a <= 'Z' ? *a + 32 : *a, y = *b >= 'A' && *b <= 'Z' ? *b + 32 : *b;
        if (x != y) return 0;
    }
    return *a == *b;
}

typedef struct sf__param_def { char name[24]; float lo, hi; } sf__param_def;
typedef struct sf__param_override { int variant, param; float lo, hi; } sf__param_override;

enum { SF__CAR_L, SF__CAR_W, SF__CAR_HB, SF__CAR_CLEAR, SF__CAR_HOOD, SF__CAR_REAR, SF__CAR_HC, SF__CAR_RAKE,
       SF__CAR_RSLOPE, SF__CAR_ROOFW, SF__CAR_RW, SF__CAR_WW, SF__CAR_TRACK, SF__CAR_WB, SF__CAR_EXP, SF__CAR_NOSE,
       SF__CAR_TAIL, SF__CAR_BULGE, SF__CAR_LIGHT, SF__CAR_N };
static const sf__param_def sf__car_params[SF__CAR_N] = {
    {"length", 0.64f, 0.76f},          {"width", 0.27f, 0.32f},           {"body height", 0.095f, 0.125f},
    {"ground clearance", 0.025f, 0.04f}, {"hood fraction", 0.22f, 0.30f}, {"rear fraction", 0.14f, 0.22f},
    {"roof height", 0.085f, 0.11f},    {"windshield rake", 0.22f, 0.32f}, {"rear window slope", 0.18f, 0.30f},
    {"roof width", 0.78f, 0.88f},      {"wheel radius", 0.056f, 0.066f},  {"wheel width", 0.036f, 0.046f},
    {"track", 0.84f, 0.92f},           {"wheelbase", 0.58f, 0.64f},       {"body squareness", 2.8f, 4.0f},
    {"nose height", 0.55f, 0.72f},     {"tail height", 0.72f, 0.9f},      {"fender bulge", 0.01f, 0.04f},
    {"light size", 0.026f, 0.036f}};
static const sf__param_override sf__car_overrides[] = {
    {1, SF__CAR_REAR, 0.05f, 0.09f}, {1, SF__CAR_RSLOPE, 0.12f, 0.2f}, {1, SF__CAR_TAIL, 0.85f, 0.98f},
    {2, SF__CAR_HOOD, 0.12f, 0.17f}, {2, SF__CAR_REAR, 0.05f, 0.08f}, {2, SF__CAR_HC, 0.12f, 0.14f},
    {2, SF__CAR_RAKE, 0.12f, 0.2f},  {2, SF__CAR_RSLOPE, 0.05f, 0.09f}, {2, SF__CAR_TAIL, 0.9f, 1.0f}};
/* Full-range changes (level 0 -> 5) per attribute: luxurious, sporty, compact, muscular, modern. */
static const float sf__car_attr[SF_FLOW_ATTRIBUTES][SF__CAR_N] = {
    /* L      W      HB     clear  hood   rear   HC     rake   rslope roofw  RW     WW     track  WB     exp    nose   tail   bulge  light */
    {0.338f, 0.078f, 0.065f, 0.0195f, 0.078f, 0.104f, 0.052f, 0, 0, 0.078f, 0.026f, 0, 0, 0.078f, 1.04f, 0, 0, 0, 0.026f},
    {0.104f, 0.104f, -0.078f, -0.026f, 0.182f, 0.052f, -0.091f, 0.208f, 0.182f, -0.156f, 0.0156f, 0.026f, 0.104f, 0, 0, -0.325f, 0, 0.052f, 0},
    {-0.435f, -0.087f, 0.029f, 0, -0.174f, -0.174f, 0.0725f, 0, 0, 0, -0.029f, -0.0145f, 0, -0.087f, 0, 0, 0.217f, 0, 0},
    {0, 0.15f, 0.1f, 0.0375f, 0.1f, 0, -0.0375f, 0, 0, -0.15f, 0.0375f, 0.05f, 0.1f, 0, 2.5f, 0.312f, 0, 0.15f, 0},
    {0.216f, 0, -0.054f, 0, -0.18f, -0.18f, 0.054f, 0.45f, 0.54f, -0.27f, 0.045f, 0, 0, 0.18f, -2.88f, -0.63f, 0.36f, 0, -0.036f}};

enum { SF__SHOE_L, SF__SHOE_SOLE, SF__SHOE_W, SF__SHOE_HEELH, SF__SHOE_HEELL, SF__SHOE_HEELTAP, SF__SHOE_UPPER,
       SF__SHOE_TOEW, SF__SHOE_TOEH, SF__SHOE_SHAFT, SF__SHOE_COLLAR, SF__SHOE_INSTEP, SF__SHOE_SPRING,
       SF__SHOE_ROUND, SF__SHOE_FLARE, SF__SHOE_HEELF, SF__SHOE_TOEF, SF__SHOE_N };
static const sf__param_def sf__shoe_params[SF__SHOE_N] = {
    {"length", 0.66f, 0.74f},        {"sole thickness", 0.025f, 0.04f}, {"sole width", 0.24f, 0.29f},
    {"heel height", 0.02f, 0.04f},   {"heel length", 0.09f, 0.13f},     {"heel taper", 0.75f, 1.0f},
    {"upper height", 0.15f, 0.19f},  {"toe width", 0.4f, 0.6f},         {"toe height", 0.065f, 0.085f},
    {"shaft height", 0.03f, 0.06f},  {"collar width", 0.17f, 0.21f},    {"instep", 0.0f, 0.03f},
    {"toe spring", 0.005f, 0.03f},   {"upper roundness", 2.3f, 3.2f},   {"sole flare", 0.0f, 0.015f},
    {"heel fraction", 0.2f, 0.26f},  {"toe cap fraction", 0.2f, 0.28f}};
static const sf__param_override sf__shoe_overrides[] = {
    {1, SF__SHOE_HEELH, 0.11f, 0.15f}, {1, SF__SHOE_HEELL, 0.06f, 0.09f}, {1, SF__SHOE_HEELTAP, 0.5f, 0.7f},
    {1, SF__SHOE_UPPER, 0.1f, 0.13f},  {1, SF__SHOE_SOLE, 0.018f, 0.025f},
    {2, SF__SHOE_SHAFT, 0.2f, 0.26f},  {2, SF__SHOE_HEELH, 0.035f, 0.06f}, {2, SF__SHOE_UPPER, 0.17f, 0.2f}};
/* fashionable, durable, comfortable, feminine, active */
static const float sf__shoe_attr[SF_FLOW_ATTRIBUTES][SF__SHOE_N] = {
    /* L     sole    W      heelh  heell  taper  upper  toew   toeh   shaft  collar instep spring round  flare  heelf  toef */
    {0.352f, -0.0264f, -0.132f, 0.132f, 0, -0.66f, -0.132f, -0.66f, -0.066f, 0, -0.088f, 0, 0.044f, -1.32f, 0, 0, 0.176f},
    {0.084f, 0.084f, 0.147f, 0, 0.105f, 0.63f, 0.126f, 0.42f, 0.084f, 0.126f, 0, 0, 0, 2.52f, 0.063f, 0.084f, 0},
    {0.156f, 0.078f, 0.26f, -0.104f, 0.13f, 0.78f, 0.13f, 0.78f, 0.104f, 0, 0.156f, 0.13f, 0, 1.56f, 0, 0, 0},
    {-0.238f, 0, -0.119f, 0.204f, -0.068f, -0.595f, -0.102f, -0.425f, -0.034f, 0, -0.068f, 0.051f, 0, 0, 0, -0.068f, 0},
    {0.224f, 0.14f, 0.14f, -0.084f, 0, 0, 0.14f, 0.42f, 0.056f, -0.112f, 0, 0.084f, 0.224f, 0, 0.084f, 0, 0.168f}};

enum { SF__CH_SW, SF__CH_SD, SF__CH_SH, SF__CH_ST, SF__CH_BH, SF__CH_TILT, SF__CH_LUMBAR, SF__CH_BT, SF__CH_BTAPER,
       SF__CH_LT, SF__CH_SPLAY, SF__CH_LTAPER, SF__CH_AH, SF__CH_AT, SF__CH_EXP, SF__CH_CREST, SF__CH_INSET, SF__CH_N };
static const sf__param_def sf__chair_params[SF__CH_N] = {
    {"seat width", 0.36f, 0.44f},    {"seat depth", 0.33f, 0.40f},      {"seat height", 0.30f, 0.36f},
    {"seat thickness", 0.03f, 0.05f}, {"back height", 0.28f, 0.36f},    {"back tilt", 0.06f, 0.16f},
    {"lumbar curve", 0.0f, 0.02f},   {"back thickness", 0.025f, 0.04f}, {"back taper", 0.8f, 1.0f},
    {"leg thickness", 0.026f, 0.036f}, {"leg splay", 0.0f, 0.02f},      {"leg taper", 0.7f, 1.0f},
    {"arm height", 0.15f, 0.2f},     {"arm thickness", 0.03f, 0.045f},  {"cushion squareness", 3.5f, 6.0f},
    {"crest", 0.0f, 0.1f},           {"leg inset", 0.025f, 0.04f}};
static const sf__param_override sf__chair_overrides[] = {
    {1, SF__CH_SW, 0.42f, 0.48f}, {1, SF__CH_BH, 0.24f, 0.3f}, {2, SF__CH_LT, 0.03f, 0.04f}};
/* comfortable, ergonomic, elegant, antique, sturdy */
static const float sf__chair_attr[SF_FLOW_ATTRIBUTES][SF__CH_N] = {
    /* SW    SD     SH     ST     BH     tilt   lumbar BT     btaper LT     splay  ltaper AH     AT     exp    crest  inset */
    {0.161f, 0.115f, -0.092f, 0.092f, 0.069f, 0.23f, 0.0345f, 0.0575f, 0, 0, 0, 0, 0.069f, 0.0345f, -2.3f, 0, 0},
    {-0.042f, -0.063f, 0.084f, 0.021f, 0.231f, -0.084f, 0.084f, 0, -0.263f, 0, 0, 0, 0.042f, 0, 0, 0, 0},
    {-0.1f, -0.04f, 0.08f, -0.03f, 0.2f, 0.08f, 0, -0.015f, -0.25f, -0.014f, 0, -0.4f, 0, -0.015f, 0, 0, 0},
    {0, 0.055f, 0.066f, 0, 0.264f, -0.132f, 0, 0.033f, 0.33f, 0.0132f, 0.055f, -0.33f, 0, 0, 3.3f, 0.33f, 0},
    {0.12f, 0.1f, -0.08f, 0.07f, -0.08f, 0, 0, 0.04f, 0.15f, 0.03f, 0.04f, 0.3f, 0, 0.03f, 3.0f, 0, 0.02f}};

enum { SF__AP_L, SF__AP_R, SF__AP_NOSE, SF__AP_TAIL, SF__AP_SPAN, SF__AP_CHORD, SF__AP_TAPER, SF__AP_SWEEP,
       SF__AP_DIH, SF__AP_THICK, SF__AP_WX, SF__AP_HTS, SF__AP_FINH, SF__AP_FINS, SF__AP_ER, SF__AP_EL,
       SF__AP_FLAT, SF__AP_UPS, SF__AP_N };
static const sf__param_def sf__plane_params[SF__AP_N] = {
    {"fuselage length", 0.66f, 0.76f}, {"fuselage radius", 0.035f, 0.048f}, {"nose fraction", 0.08f, 0.13f},
    {"tail fraction", 0.2f, 0.28f},    {"wing span", 0.58f, 0.72f},         {"root chord", 0.12f, 0.16f},
    {"wing taper", 0.28f, 0.42f},      {"wing sweep", 0.25f, 0.5f},         {"dihedral", 0.02f, 0.08f},
    {"wing thickness", 0.09f, 0.13f},  {"wing position", 0.36f, 0.44f},     {"tail span", 0.2f, 0.27f},
    {"fin height", 0.1f, 0.13f},       {"fin sweep", 0.5f, 0.9f},           {"engine radius", 0.018f, 0.025f},
    {"engine length", 0.08f, 0.11f},   {"fuselage roundness", 0.88f, 1.0f}, {"tail upsweep", 0.01f, 0.025f}};
static const sf__param_override sf__plane_overrides[] = {
    {1, SF__AP_SWEEP, 0.05f, 0.2f}, {1, SF__AP_DIH, -0.02f, 0.02f}, {2, SF__AP_SPAN, 0.66f, 0.72f}};
/* fighter, fast, stealth, sleek, civilian */
static const float sf__plane_attr[SF_FLOW_ATTRIBUTES][SF__AP_N] = {
    /* L      R      nose   tail   span   chord  taper  sweep  dih    thick  wx     hts    finh   fins   er     el     flat   ups */
    {-0.2f, 0.0125f, 0.075f, 0, -0.425f, 0.125f, -0.25f, 0.625f, -0.075f, -0.05f, 0.075f, -0.1f, 0.0375f, 0.375f, -0.0125f, 0, 0, 0},
    {0.12f, -0.04f, 0.4f, 0.156f, -0.5f, 0, -0.519f, 1.2f, 0, -0.13f, 0, -0.13f, 0, 0.8f, -0.0208f, 0.104f, 0, 0},
    {0, 0.0264f, 0.088f, 0, -0.132f, 0.264f, -0.55f, 0.99f, -0.22f, -0.11f, 0, 0.088f, -0.176f, 0, -0.0264f, 0, -0.99f, -0.044f},
    {0.425f, -0.0472f, 0.163f, 0.271f, 0.236f, -0.109f, -0.326f, 0.543f, 0, -0.0814f, 0, 0.109f, 0, 0.543f, 0, 0.0814f, 0, 0.0407f},
    {0.207f, 0.0575f, -0.101f, 0, 0.506f, 0.101f, 0.304f, -0.92f, 0.253f, 0.101f, 0, 0.152f, 0.101f, -0.759f, 0.0354f, 0.101f, 0, 0}};

typedef struct sf__category_def {
    char name[12];
    char variants[SF_SHAPE_VARIANTS][20];
    char attributes[SF_FLOW_ATTRIBUTES][16];
} sf__category_def;
static const sf__category_def sf__categories[SF_SHAPE_CATEGORY_COUNT] = {
    {"car", {"sedan", "hatchback", "van"}, {"luxurious", "sporty", "compact", "muscular", "modern"}},
    {"shoe", {"flat", "heel", "boot"}, {"fashionable", "durable", "comfortable", "feminine", "active"}},
    {"chair", {"four-legged", "armchair", "pedestal"}, {"comfortable", "ergonomic", "elegant", "antique", "sturdy"}},
    {"airplane", {"low-wing", "high-wing T-tail", "four-engine"}, {"fighter", "fast", "stealth", "sleek", "civilian"}}};

static int sf__shape_table(int category, const sf__param_def **defs, const sf__param_override **ov, int *n_ov,
                           const float **attr)
{
    switch (category) {
    case SF_SHAPE_CAR:
        *defs = sf__car_params; *ov = sf__car_overrides; *n_ov = (int)(sizeof sf__car_overrides / sizeof *sf__car_overrides);
        *attr = &sf__car_attr[0][0]; return SF__CAR_N;
    case SF_SHAPE_SHOE:
        *defs = sf__shoe_params; *ov = sf__shoe_overrides; *n_ov = (int)(sizeof sf__shoe_overrides / sizeof *sf__shoe_overrides);
        *attr = &sf__shoe_attr[0][0]; return SF__SHOE_N;
    case SF_SHAPE_CHAIR:
        *defs = sf__chair_params; *ov = sf__chair_overrides; *n_ov = (int)(sizeof sf__chair_overrides / sizeof *sf__chair_overrides);
        *attr = &sf__chair_attr[0][0]; return SF__CH_N;
    case SF_SHAPE_AIRPLANE:
        *defs = sf__plane_params; *ov = sf__plane_overrides; *n_ov = (int)(sizeof sf__plane_overrides / sizeof *sf__plane_overrides);
        *attr = &sf__plane_attr[0][0]; return SF__AP_N;
    default: return 0;
    }
}

SFDEF const char *sf_shape_category_name(int category)
{
    return category >= 0 && category < SF_SHAPE_CATEGORY_COUNT ? sf__categories[category].name : NULL;
}
SFDEF int sf_shape_category_from_name(const char *name)
{
    int c;
    if (!name) return -1;
    for (c = 0; c < SF_SHAPE_CATEGORY_COUNT; c++)
        if (sf__strieq(name, sf__categories[c].name)) return c;
    return -1;
}
SFDEF int sf_shape_n_params(int category)
{
    const sf__param_def *d; const sf__param_override *o; const float *a; int no;
    return sf__shape_table(category, &d, &o, &no, &a);
}
SFDEF const char *sf_shape_param_name(int category, int param)
{
    const sf__param_def *d; const sf__param_override *o; const float *a; int no;
    int n = sf__shape_table(category, &d, &o, &no, &a);
    return param >= 0 && param < n ? d[param].name : NULL;
}
SFDEF const char *sf_shape_variant_name(int category, int variant)
{
    if (category < 0 || category >= SF_SHAPE_CATEGORY_COUNT || variant < 0 || variant >= SF_SHAPE_VARIANTS) return NULL;
    return sf__categories[category].variants[variant];
}
SFDEF const char *sf_shape_attribute_name(int category, int attribute)
{
    if (category < 0 || category >= SF_SHAPE_CATEGORY_COUNT || attribute < 0 || attribute >= SF_FLOW_ATTRIBUTES) return NULL;
    return sf__categories[category].attributes[attribute];
}
SFDEF int sf_shape_attribute_from_name(int category, const char *name)
{
    int a;
    if (category < 0 || category >= SF_SHAPE_CATEGORY_COUNT || !name) return -1;
    for (a = 0; a < SF_FLOW_ATTRIBUTES; a++)
        if (sf__strieq(name, sf__categories[category].attributes[a])) return a;
    return -1;
}
SFDEF float sf_shape_attribute_delta(int category, int attribute, int param)
{
    const sf__param_def *d; const sf__param_override *o; const float *a; int no;
    int n = sf__shape_table(category, &d, &o, &no, &a);
    if (attribute < 0 || attribute >= SF_FLOW_ATTRIBUTES || param < 0 || param >= n) return 0;
    return a[attribute * n + param];
}
SFDEF void sf_shape_category_cube(int category, sf_cube *cube)
{
    int k;
    (void)category;   /* one cube for all four today; the parameter keeps room for another */
    for (k = 0; k < 3; k++) { cube->lo[k] = -0.5f; cube->hi[k] = 0.5f; }
}

SFDEF sf_result sf_shape_sample(sf_context *ctx, int category, sf_rng *rng, sf_shape_params *out)
{
    const sf__param_def *d; const sf__param_override *o; const float *a;
    int no, n, j, k;
    if (!rng || !out) return sf_error(ctx, SF_ERR_INVALID, "shape sample: NULL argument");
    n = sf__shape_table(category, &d, &o, &no, &a);
    if (!n) return sf_error(ctx, SF_ERR_RANGE, "shape sample: category %d is not one of the %d", category, SF_SHAPE_CATEGORY_COUNT);
    memset(out, 0, sizeof *out);
    out->category = category;
    out->variant = (int)sf_rng_below(rng, SF_SHAPE_VARIANTS);
    for (j = 0; j < n; j++) {
        float lo = d[j].lo, hi = d[j].hi;
        for (k = 0; k < no; k++)
            if (o[k].variant == out->variant && o[k].param == j) { lo = o[k].lo; hi = o[k].hi; }
        out->value[j] = lo + (hi - lo) * sf_rng_uniform(rng);
    }
    return SF_OK;
}

SFDEF sf_result sf_shape_at_level(sf_context *ctx, const sf_shape_params *base, int attribute, float level,
                                  sf_shape_params *out)
{
    const sf__param_def *d; const sf__param_override *o; const float *a;
    int no, n, j;
    float t;
    if (!base || !out) return sf_error(ctx, SF_ERR_INVALID, "shape at level: NULL argument");
    n = sf__shape_table(base->category, &d, &o, &no, &a);
    if (!n) return sf_error(ctx, SF_ERR_RANGE, "shape at level: category %d is not one of the %d", base->category, SF_SHAPE_CATEGORY_COUNT);
    if (attribute < 0 || attribute >= SF_FLOW_ATTRIBUTES)
        return sf_error(ctx, SF_ERR_RANGE, "shape at level: attribute %d is not in [0, %d)", attribute, SF_FLOW_ATTRIBUTES);
    if (!(level >= 0 && level <= SF_FLOW_LEVELS - 1))
        return sf_error(ctx, SF_ERR_RANGE, "shape at level: level %g is not in [0, %d]", (double)level, SF_FLOW_LEVELS - 1);
    if (out != base) *out = *base;
    t = level / (float)(SF_FLOW_LEVELS - 1) - 0.5f;
    for (j = 0; j < n; j++) out->value[j] = base->value[j] + t * a[attribute * n + j];
    return SF_OK;
}

/* --- procedural shapes: the part builder --------------------------------------------------------
   A part is a generalized cylinder: stations along a spine, each a superellipse
   |x / a|^e + |y / b|^e = 1 in the plane across the spine's tangent t, with x along the part's
   side axis u (the hint made perpendicular to t) and y along v = t x u; the ends are closed by
   fans to the first and last centers. Vertices: rings of `segs`, then the two cap centers. */
typedef struct sf__station { float c[3]; float a, b, e; } sf__station;
typedef struct sf__shape_builder {
    sf_mesh *m;                  /* NULL while counting */
    sf_shape_parts *parts;
    int nv, nf;
} sf__shape_builder;

static void sf__sb_part(sf__shape_builder *B, const char *name)
{
    sf_shape_parts *P = B->parts;
    if (P->n_parts >= SF_SHAPE_MAX_PARTS) return;   /* the templates stay below the limit */
    P->first_face[P->n_parts] = B->nf;
    P->first_vertex[P->n_parts] = B->nv;
    snprintf(P->name[P->n_parts], sizeof P->name[0], "%s", name);
    P->n_parts++;
    P->first_face[P->n_parts] = B->nf;
    P->first_vertex[P->n_parts] = B->nv;
}

static float sf__spow(float c, float p) { return c < 0 ? -powf(-c, p) : powf(c, p); }

static void sf__sb_sweep(sf__shape_builder *B, const sf__station *st, int n, int segs, const float hint[3])
{
    int i, j, v0 = B->nv;
    float prev_t[3] = {0, 0, 0};
    if (B->m) {
        float *P = B->m->positions;
        int32_t *F = B->m->faces;
        for (i = 0; i < n; i++) {
            const sf__station *s = &st[i];
            const float *c0 = st[i > 0 ? i - 1 : 0].c, *c1 = st[i < n - 1 ? i + 1 : n - 1].c;
            float t[3], u[3], v[3], len, dot;
            int k;
            for (k = 0; k < 3; k++) t[k] = c1[k] - c0[k];
            len = sqrtf(t[0] * t[0] + t[1] * t[1] + t[2] * t[2]);
            if (len < 1e-9f) { memcpy(t, prev_t, sizeof t); if (i == 0) { t[0] = hint[1]; t[1] = hint[2]; t[2] = hint[0]; } }
            else for (k = 0; k < 3; k++) t[k] /= len;
            memcpy(prev_t, t, sizeof t);
            dot = hint[0] * t[0] + hint[1] * t[1] + hint[2] * t[2];
            for (k = 0; k < 3; k++) u[k] = hint[k] - dot * t[k];
            len = sqrtf(u[0] * u[0] + u[1] * u[1] + u[2] * u[2]);
            for (k = 0; k < 3; k++) u[k] /= len > 1e-9f ? len : 1;
            v[0] = t[1] * u[2] - t[2] * u[1]; v[1] = t[2] * u[0] - t[0] * u[2]; v[2] = t[0] * u[1] - t[1] * u[0];
            for (j = 0; j < segs; j++) {
                double th = 2.0 * 3.14159265358979323846 * j / segs;
                float pe = 2.0f / (s->e > 0.5f ? s->e : 0.5f);
                float x = s->a * sf__spow((float)cos(th), pe), y = s->b * sf__spow((float)sin(th), pe);
                float *q = P + 3 * (size_t)(v0 + i * segs + j);
                for (k = 0; k < 3; k++) q[k] = s->c[k] + x * u[k] + y * v[k];
            }
        }
        memcpy(P + 3 * (size_t)(v0 + n * segs), st[0].c, 3 * sizeof(float));
        memcpy(P + 3 * (size_t)(v0 + n * segs + 1), st[n - 1].c, 3 * sizeof(float));
        F += 3 * (size_t)B->nf;
        for (i = 0; i + 1 < n; i++)
            for (j = 0; j < segs; j++) {
                int32_t a00 = v0 + i * segs + j, a01 = v0 + i * segs + (j + 1) % segs;
                int32_t a10 = a00 + segs, a11 = a01 + segs;
                /* the ring runs counter-clockwise about t, so (around, along) faces outward */
                F[0] = a00; F[1] = a01; F[2] = a11;
                F[3] = a00; F[4] = a11; F[5] = a10;
                F += 6;
            }
        for (j = 0; j < segs; j++) {
            int32_t jn = (j + 1) % segs;
            F[0] = v0 + n * segs; F[1] = v0 + jn; F[2] = v0 + j;                               /* start cap faces -t */
            F[3] = v0 + n * segs + 1; F[4] = v0 + (n - 1) * segs + j; F[5] = v0 + (n - 1) * segs + jn;   /* end cap +t */
            F += 6;
        }
    }
    B->nv += n * segs + 2;
    B->nf += 2 * segs * (n - 1) + 2 * segs;
    B->parts->first_face[B->parts->n_parts] = B->nf;
    B->parts->first_vertex[B->parts->n_parts] = B->nv;
}

static float sf__clamp01(float x) { return x < 0 ? 0 : x > 1 ? 1 : x; }
static float sf__smooth01(float x) { x = sf__clamp01(x); return x * x * (3 - 2 * x); }
static float sf__lerpf(float a, float b, float t) { return a + (b - a) * t; }
/* 1 in the middle of [0, 1], falling like a quarter ellipse over the last r at either end (to a
   small floor, so that the end caps keep a little area). */
static float sf__round_end(float t, float r)
{
    float d = t < 1 - t ? t : 1 - t, x;
    if (r <= 0 || d >= r) return 1;
    x = 1 - d / r;
    x = 1 - x * x;
    return x > 0.0064f ? sqrtf(x) : 0.08f;
}
static void sf__st_set(sf__station *s, float x, float y, float z, float a, float b, float e)
{
    s->c[0] = x; s->c[1] = y; s->c[2] = z; s->a = a > 1e-4f ? a : 1e-4f; s->b = b > 1e-4f ? b : 1e-4f; s->e = e;
}
#define SF__MAX_STATIONS 64
static const float sf__axis_x[3] = {1, 0, 0}, sf__axis_y[3] = {0, 1, 0}, sf__axis_z[3] = {0, 0, 1};

/* car: body, cabin, four wheels, head and tail lights. +x forward, ground at y = -0.2. */
static float sf__car_body_height(const float *v, float t)
{
    float h = v[SF__CAR_HB];
    float hood = v[SF__CAR_HOOD], rear = v[SF__CAR_REAR];
    if (t > 1 - hood) h *= 1 - (1 - v[SF__CAR_NOSE]) * sf__smooth01((t - (1 - hood)) / hood);
    if (t < rear) h *= 1 - (1 - v[SF__CAR_TAIL]) * sf__smooth01((rear - t) / rear);
    return h;
}
static void sf__build_car(sf__shape_builder *B, const sf_shape_params *p)
{
    const float *v = p->value;
    sf__station st[SF__MAX_STATIONS];
    const float G = -0.2f;
    float L = v[SF__CAR_L], W = v[SF__CAR_W], C = v[SF__CAR_CLEAR], Rw = v[SF__CAR_RW], wb = v[SF__CAR_WB] * L;
    float xr, xf, Lc, ex = v[SF__CAR_EXP];
    int i, k, M = 48, S = 48;
    sf__sb_part(B, "body");
    for (i = 0; i < M; i++) {
        float t = (float)i / (M - 1), x = -L / 2 + L * t, h = sf__car_body_height(v, t), bump = 0;
        for (k = -1; k <= 1; k += 2) { float d = (x - k * wb / 2) / (1.3f * Rw); bump += expf(-d * d); }
        h *= sqrtf(sf__round_end(t, 0.05f));
        sf__st_set(&st[i], x, G + C + h / 2, 0, W / 2 * sf__round_end(t, 0.07f) * (1 + v[SF__CAR_BULGE] * bump), h / 2, ex);
    }
    sf__sb_sweep(B, st, M, S, sf__axis_z);
    sf__sb_part(B, "cabin");
    xr = -L / 2 + v[SF__CAR_REAR] * L; xf = L / 2 - v[SF__CAR_HOOD] * L; Lc = xf - xr;
    M = 36;
    for (i = 0; i < M; i++) {
        float t = (float)i / (M - 1), x = xr + Lc * t, f = 1, tb = (x + L / 2) / L, hb = sf__car_body_height(v, tb), y0, y1;
        if (t > 1 - v[SF__CAR_RAKE]) f = (1 - t) / v[SF__CAR_RAKE];
        if (t < v[SF__CAR_RSLOPE]) f = t / v[SF__CAR_RSLOPE];
        f = sf__smooth01(f);
        y0 = G + C + 0.7f * hb;
        y1 = G + C + hb + v[SF__CAR_HC] * (f > 0.05f ? f : 0.05f);
        sf__st_set(&st[i], x, (y0 + y1) / 2, 0, W / 2 * v[SF__CAR_ROOFW] * (0.9f + 0.1f * f), (y1 - y0) / 2, ex + 0.5f);
    }
    sf__sb_sweep(B, st, M, S, sf__axis_z);
    for (k = 0; k < 4; k++) {
        static const float prof[6] = {0.78f, 0.96f, 1, 1, 0.96f, 0.78f};
        float xc = (k & 1 ? -1 : 1) * wb / 2, zc = (k & 2 ? -1 : 1) * v[SF__CAR_TRACK] * W / 2, ww = v[SF__CAR_WW];
        sf__sb_part(B, "wheel");
        for (i = 0; i < 6; i++) sf__st_set(&st[i], xc, G + Rw, zc - ww / 2 + ww * i / 5.0f, Rw * prof[i], Rw * prof[i], 2);
        sf__sb_sweep(B, st, 6, 32, sf__axis_x);
    }
    for (k = 0; k < 4; k++) {
        float ls = v[SF__CAR_LIGHT], front = k < 2 ? 1.0f : -1.0f, tb = k < 2 ? 0.985f : 0.015f;
        float xc = front * (L / 2 - 0.6f * ls), zc = (k & 1 ? -1 : 1) * W / 2 * 0.62f;
        float yc = G + C + sf__car_body_height(v, tb) * (k < 2 ? 0.62f : 0.72f);
        sf__sb_part(B, k < 2 ? "headlight" : "taillight");
        for (i = 0; i < 6; i++) {
            float t = i / 5.0f, r = sf__round_end(t, 0.5f);
            sf__st_set(&st[i], xc - ls * 0.6f + 1.2f * ls * t, yc, zc, ls * 0.9f * r, ls * 0.45f * r, 2.5f);
        }
        sf__sb_sweep(B, st, 6, 16, sf__axis_z);
    }
}

/* shoe: sole, heel, upper, toe cap, collar. +x to the toe, ground at y = -0.3. */
static float sf__shoe_width(const float *v, float t)
{
    float w;
    if (t < 0.35f) w = sf__lerpf(0.66f, 0.6f, sf__smooth01(t / 0.35f));
    else if (t < 0.7f) w = sf__lerpf(0.6f, 1.0f, sf__smooth01((t - 0.35f) / 0.35f));
    else w = sf__lerpf(1.0f, v[SF__SHOE_TOEW], powf(sf__smooth01((t - 0.7f) / 0.3f), 1.5f));
    return v[SF__SHOE_W] / 2 * w;
}
static float sf__shoe_sole_y(const float *v, float t)   /* the sole's underside above the ground */
{
    float hf = v[SF__SHOE_HEELF], y = 0;
    if (t < 0.68f) y = v[SF__SHOE_HEELH] * (1 - sf__smooth01((t - hf) / (0.68f - hf)));
    if (t > 0.84f) { float s = (t - 0.84f) / 0.16f; y += v[SF__SHOE_SPRING] * s * s; }
    return y;
}
static float sf__shoe_upper_h(const float *v, float t)
{
    float base = t < 0.3f ? v[SF__SHOE_UPPER]
                          : sf__lerpf(v[SF__SHOE_UPPER], v[SF__SHOE_TOEH], sf__smooth01((t - 0.3f) / 0.62f));
    float d = (t - 0.48f) / 0.12f;
    return base + v[SF__SHOE_INSTEP] * expf(-d * d);
}
static void sf__build_shoe(sf__shape_builder *B, const sf_shape_params *p)
{
    const float *v = p->value;
    sf__station st[SF__MAX_STATIONS];
    const float G = -0.3f;
    float L = v[SF__SHOE_L], ts = v[SF__SHOE_SOLE];
    int i, M;
    sf__sb_part(B, "sole");
    M = 44;
    for (i = 0; i < M; i++) {
        float t = (float)i / (M - 1), r = sf__round_end(t, 0.04f);
        sf__st_set(&st[i], -L / 2 + L * t, G + sf__shoe_sole_y(v, t) + ts / 2, 0,
                   sf__shoe_width(v, t) * (1 + 4 * v[SF__SHOE_FLARE]) * r, ts / 2 * sqrtf(r), 4);
    }
    sf__sb_sweep(B, st, M, 36, sf__axis_z);
    sf__sb_part(B, "heel");
    {
        float tc = v[SF__SHOE_HEELF] * 0.55f, xc = -L / 2 + L * tc, top = sf__shoe_sole_y(v, tc) + ts * 0.6f;
        float hw = sf__shoe_width(v, tc) * 0.85f;
        M = 10;
        for (i = 0; i < M; i++) {
            float s = (float)i / (M - 1), tap = sf__lerpf(v[SF__SHOE_HEELTAP], 1, s);
            sf__st_set(&st[i], xc, G + top * s, 0, v[SF__SHOE_HEELL] / 2 * tap, hw * tap, 3);
        }
        sf__sb_sweep(B, st, M, 28, sf__axis_x);
    }
    sf__sb_part(B, "upper");
    M = 48;
    for (i = 0; i < M; i++) {
        float t = 0.005f + 0.965f * i / (M - 1), r = sf__round_end((float)i / (M - 1), 0.06f), h = sf__shoe_upper_h(v, t);
        float y0 = G + sf__shoe_sole_y(v, t) + ts * 0.35f;
        sf__st_set(&st[i], -L / 2 + L * t, y0 + h * r / 2, 0, sf__shoe_width(v, t) * 0.94f * sqrtf(r), h * r / 2, v[SF__SHOE_ROUND]);
    }
    sf__sb_sweep(B, st, M, 40, sf__axis_z);
    sf__sb_part(B, "toe cap");
    M = 20;
    for (i = 0; i < M; i++) {
        float s = (float)i / (M - 1), t = 1 - v[SF__SHOE_TOEF] + (v[SF__SHOE_TOEF] - 0.005f) * s, r = sf__round_end(s, 0.3f);
        float h = v[SF__SHOE_TOEH] * 1.08f, y0 = G + sf__shoe_sole_y(v, t) + ts * 0.6f;
        sf__st_set(&st[i], -L / 2 + L * t, y0 + h * r / 2, 0, sf__shoe_width(v, t) * 0.97f * r, h * r / 2, 2.3f);
    }
    sf__sb_sweep(B, st, M, 36, sf__axis_z);
    sf__sb_part(B, "collar");
    {
        float tc = 0.24f, xc = -L / 2 + L * tc, base = G + sf__shoe_sole_y(v, tc) + ts + v[SF__SHOE_UPPER] * 0.55f;
        float top = G + sf__shoe_sole_y(v, tc) + ts + v[SF__SHOE_UPPER] + v[SF__SHOE_SHAFT], cw = v[SF__SHOE_COLLAR] / 2;
        M = 12;
        for (i = 0; i < M; i++) {
            float s = (float)i / (M - 1), r = sqrtf(sf__round_end(s, 0.12f));
            sf__st_set(&st[i], xc - 0.03f * s, sf__lerpf(base, top, s), 0, cw * 1.15f * r, cw * 0.9f * r, 2.2f);
        }
        sf__sb_sweep(B, st, M, 32, sf__axis_x);
    }
}

/* chair: seat, back, four legs (or a column and a five-spoke base), arms. Facing +x, ground at
   y = -0.46. */
static void sf__build_chair(sf__shape_builder *B, const sf_shape_params *p)
{
    const float *v = p->value;
    sf__station st[SF__MAX_STATIONS];
    const float G = -0.46f;
    float sw = v[SF__CH_SW], sd = v[SF__CH_SD], sh = v[SF__CH_SH], sth = v[SF__CH_ST], bt = v[SF__CH_BT];
    float ys = G + sh;   /* seat top */
    int i, k, M;
    sf__sb_part(B, "seat");
    M = 24;
    for (i = 0; i < M; i++) {
        float t = (float)i / (M - 1), r = powf(sf__round_end(t, 0.1f), 0.35f);
        sf__st_set(&st[i], 0.01f, ys - sth / 2, -sw / 2 + sw * t, sd / 2 * r, sth / 2 * r, v[SF__CH_EXP]);
    }
    sf__sb_sweep(B, st, M, 48, sf__axis_x);
    sf__sb_part(B, "back");
    M = 36;
    for (i = 0; i < M; i++) {
        float s = (float)i / (M - 1), y = ys - sth * 0.5f + (v[SF__CH_BH] + sth * 0.5f) * s;
        float lum = (s - 0.3f) / 0.18f, r = powf(sf__round_end(s, 0.1f), 0.35f);
        float w = sw / 2 * sf__lerpf(1, v[SF__CH_BTAPER], s) * (1 + v[SF__CH_CREST] * sf__smooth01((s - 0.75f) / 0.25f));
        float x = -sd / 2 + bt / 2 - v[SF__CH_TILT] * (y - ys) + v[SF__CH_LUMBAR] * expf(-lum * lum);
        sf__st_set(&st[i], x, y, 0, bt / 2 * r, w * r, 4);
    }
    sf__sb_sweep(B, st, M, 40, sf__axis_x);
    if (p->variant != 2) {
        for (k = 0; k < 4; k++) {
            float sx = k & 1 ? -1.0f : 1.0f, sz = k & 2 ? -1.0f : 1.0f, lt = v[SF__CH_LT], in = v[SF__CH_INSET];
            float xl = sx * (sd / 2 - in), zl = sz * (sw / 2 - in), top = ys - sth * 0.8f;
            sf__sb_part(B, "leg");
            M = 12;
            for (i = 0; i < M; i++) {
                float s = (float)i / (M - 1), rr = lt / 2 * sf__lerpf(v[SF__CH_LTAPER], 1, s);
                sf__st_set(&st[i], xl + sx * v[SF__CH_SPLAY] * (1 - s), sf__lerpf(G, top, s), zl + sz * v[SF__CH_SPLAY] * (1 - s), rr, rr, 2.4f);
            }
            sf__sb_sweep(B, st, M, 20, sf__axis_x);
        }
    } else {
        float lt = v[SF__CH_LT], base = G + 0.035f, top = ys - sth * 0.8f, reach = 0.5f * (sw > sd ? sw : sd);
        sf__sb_part(B, "column");
        M = 14;
        for (i = 0; i < M; i++) {
            float s = (float)i / (M - 1), rr = lt * sf__lerpf(1.1f, 0.8f, s);
            sf__st_set(&st[i], 0, sf__lerpf(base, top, s), 0, rr, rr, 2);
        }
        sf__sb_sweep(B, st, M, 24, sf__axis_x);
        for (k = 0; k < 5; k++) {
            double ang = 2 * 3.14159265358979323846 * k / 5;
            float dx = (float)cos(ang), dz = (float)sin(ang);
            sf__sb_part(B, "spoke");
            M = 10;
            for (i = 0; i < M; i++) {
                float s = (float)i / (M - 1), rr = lt * 0.5f * sf__lerpf(1.2f, 0.8f, s) * sqrtf(sf__round_end(s * 0.5f + 0.5f, 0.12f));
                sf__st_set(&st[i], dx * reach * s, base - (0.01f + 0.5f * v[SF__CH_SPLAY]) * s, dz * reach * s, rr, rr * 0.8f, 2.5f);
            }
            sf__sb_sweep(B, st, M, 16, sf__axis_y);
        }
    }
    if (p->variant == 1) {
        float at = v[SF__CH_AT], ya = ys + v[SF__CH_AH];
        for (k = 0; k < 2; k++) {
            float sz = k ? -1.0f : 1.0f, za = sz * (sw / 2 - at / 2);
            sf__sb_part(B, "armrest");
            M = 16;
            for (i = 0; i < M; i++) {
                float t = (float)i / (M - 1), r = powf(sf__round_end(t, 0.12f), 0.4f);
                sf__st_set(&st[i], -sd / 2 + (sd * 0.95f) * t, ya, za, at / 2 * r, at / 2 * 0.75f * r, 3);
            }
            sf__sb_sweep(B, st, M, 24, sf__axis_z);
            sf__sb_part(B, "arm support");
            M = 8;
            for (i = 0; i < M; i++) {
                float s = (float)i / (M - 1);
                sf__st_set(&st[i], sd / 2 * 0.72f, sf__lerpf(ys - sth * 0.5f, ya, s), za, at * 0.32f, at * 0.32f, 2);
            }
            sf__sb_sweep(B, st, M, 16, sf__axis_x);
        }
    }
}

/* airplane: fuselage, wings, tail planes, fin, engines. Nose at +x, span along z. */
static void sf__build_airplane(sf__shape_builder *B, const sf_shape_params *p)
{
    const float *v = p->value;
    sf__station st[SF__MAX_STATIONS];
    float Lf = v[SF__AP_L], Rf = v[SF__AP_R], span = v[SF__AP_SPAN], rc = v[SF__AP_CHORD];
    float wy = p->variant == 1 ? 0.6f * Rf : -0.55f * Rf, ytail, xle_root = Lf / 2 - v[SF__AP_WX] * Lf, finh = v[SF__AP_FINH];
    int i, k, M, side, n_eng = p->variant == 2 ? 4 : 2;
    sf__sb_part(B, "fuselage");
    M = 56;
    for (i = 0; i < M; i++) {
        float t = (float)i / (M - 1), r = Rf, yc = 0;
        if (t > 1 - v[SF__AP_NOSE]) { float s = (1 - t) / v[SF__AP_NOSE]; r = Rf * sqrtf(s * (2 - s)); if (r < 0.06f * Rf) r = 0.06f * Rf; }
        if (t < v[SF__AP_TAIL]) {
            float s = sf__smooth01(t / v[SF__AP_TAIL]);
            r = Rf * (0.14f + 0.86f * s);
            yc = v[SF__AP_UPS] * (1 - s) + (Rf - r) * 0.6f;
        }
        if (i == 0) r *= 0.5f;
        sf__st_set(&st[i], -Lf / 2 + Lf * t, yc, 0, r, r * v[SF__AP_FLAT], 2);
    }
    sf__sb_sweep(B, st, M, 40, sf__axis_z);
    ytail = v[SF__AP_UPS] + Rf * 0.5f;
    for (side = 0; side < 2; side++) {
        float sz = side ? -1.0f : 1.0f;
        sf__sb_part(B, "wing");
        M = 22;
        for (i = 0; i < M; i++) {
            float s = (float)i / (M - 1), c = rc * sf__lerpf(1, v[SF__AP_TAPER], s), zz = s * span / 2;
            float r = sqrtf(sf__round_end(s * 0.5f + 0.5f, 0.06f));
            float xle = xle_root - v[SF__AP_SWEEP] * zz;
            sf__st_set(&st[i], xle - c / 2, wy + v[SF__AP_DIH] * zz, sz * zz, c / 2 * r, v[SF__AP_THICK] * c / 2 * r, 2);
        }
        sf__sb_sweep(B, st, M, 32, sf__axis_x);
    }
    for (side = 0; side < 2; side++) {
        float sz = side ? -1.0f : 1.0f, yt = p->variant == 1 ? ytail * 0.5f + finh * 0.96f : ytail * 0.6f;
        float ct = rc * 0.55f, xle0 = -Lf / 2 + 0.2f * Lf;
        sf__sb_part(B, "tail plane");
        M = 12;
        for (i = 0; i < M; i++) {
            float s = (float)i / (M - 1), c = ct * sf__lerpf(1, 0.5f, s), zz = s * v[SF__AP_HTS] / 2;
            float r = sqrtf(sf__round_end(s * 0.5f + 0.5f, 0.08f)), xle = xle0 - v[SF__AP_SWEEP] * 1.1f * zz - (p->variant == 1 ? v[SF__AP_FINS] * finh * 0.9f : 0);
            sf__st_set(&st[i], xle - c / 2, yt, sz * zz, c / 2 * r, 0.1f * c / 2 * r, 2);
        }
        sf__sb_sweep(B, st, M, 24, sf__axis_x);
    }
    sf__sb_part(B, "fin");
    M = 14;
    for (i = 0; i < M; i++) {
        float s = (float)i / (M - 1), cf = rc * 0.7f * sf__lerpf(1, 0.6f, s), yy = ytail * 0.5f + finh * s;
        float r = sqrtf(sf__round_end(s * 0.5f + 0.5f, 0.08f)), xle = -Lf / 2 + 0.24f * Lf - v[SF__AP_FINS] * finh * s;
        sf__st_set(&st[i], xle - cf / 2, yy, 0, cf / 2 * r, 0.11f * cf / 2 * r, 2);
    }
    sf__sb_sweep(B, st, M, 24, sf__axis_x);
    for (k = 0; k < n_eng; k++) {
        static const float prof[10] = {0.7f, 0.92f, 1, 1, 1, 0.98f, 0.94f, 0.86f, 0.74f, 0.55f};
        float frac = n_eng == 2 ? 0.34f : (k < 2 ? 0.28f : 0.56f), sz = k & 1 ? -1.0f : 1.0f, zz = frac * span / 2;
        float c = rc * sf__lerpf(1, v[SF__AP_TAPER], frac), xle = xle_root - v[SF__AP_SWEEP] * zz;
        float er = v[SF__AP_ER], el = v[SF__AP_EL], yc = wy + v[SF__AP_DIH] * zz - v[SF__AP_THICK] * c * 0.3f - er * 1.1f;
        float x0 = xle + 0.35f * el;
        (void)c;
        sf__sb_part(B, "engine");
        for (i = 0; i < 10; i++) sf__st_set(&st[i], x0 - el * i / 9.0f, yc, sz * zz, er * prof[i], er * prof[i], 2);
        sf__sb_sweep(B, st, 10, 24, sf__axis_z);
    }
}

/* A smooth floor: about x above f, never below f (softplus of width w = f / 2), so that a
   parameter pushed past its limit by an attribute keeps a valid shape and a smooth path. */
static float sf__soft_floor(float x, float f)
{
    float w = 0.5f * fabsf(f) + 1e-6f, z = (x - f) / w;
    return f + w * (z > 20 ? z : log1pf(expf(z)));
}
static void sf__shape_floors(sf_shape_params *q)
{
    float *v = q->value;
    switch (q->category) {
    case SF_SHAPE_CAR:
        v[SF__CAR_HOOD] = sf__soft_floor(v[SF__CAR_HOOD], 0.05f); v[SF__CAR_REAR] = sf__soft_floor(v[SF__CAR_REAR], 0.025f);
        v[SF__CAR_RAKE] = sf__soft_floor(v[SF__CAR_RAKE], 0.05f); v[SF__CAR_RSLOPE] = sf__soft_floor(v[SF__CAR_RSLOPE], 0.03f);
        v[SF__CAR_EXP] = sf__soft_floor(v[SF__CAR_EXP], 1.8f); v[SF__CAR_HC] = sf__soft_floor(v[SF__CAR_HC], 0.03f);
        break;
    case SF_SHAPE_SHOE:
        v[SF__SHOE_HEELH] = sf__soft_floor(v[SF__SHOE_HEELH], 0.006f); v[SF__SHOE_TOEW] = sf__soft_floor(v[SF__SHOE_TOEW], 0.18f);
        v[SF__SHOE_HEELTAP] = sf__soft_floor(v[SF__SHOE_HEELTAP], 0.25f); v[SF__SHOE_ROUND] = sf__soft_floor(v[SF__SHOE_ROUND], 1.8f);
        v[SF__SHOE_SHAFT] = sf__soft_floor(v[SF__SHOE_SHAFT], 0.01f); v[SF__SHOE_SOLE] = sf__soft_floor(v[SF__SHOE_SOLE], 0.01f);
        v[SF__SHOE_SPRING] = sf__soft_floor(v[SF__SHOE_SPRING], 0.003f); v[SF__SHOE_UPPER] = sf__soft_floor(v[SF__SHOE_UPPER], 0.06f);
        v[SF__SHOE_TOEH] = sf__soft_floor(v[SF__SHOE_TOEH], 0.03f);
        break;
    case SF_SHAPE_CHAIR:
        v[SF__CH_EXP] = sf__soft_floor(v[SF__CH_EXP], 2.0f); v[SF__CH_LTAPER] = sf__soft_floor(v[SF__CH_LTAPER], 0.3f);
        v[SF__CH_BTAPER] = sf__soft_floor(v[SF__CH_BTAPER], 0.4f); v[SF__CH_LT] = sf__soft_floor(v[SF__CH_LT], 0.012f);
        v[SF__CH_ST] = sf__soft_floor(v[SF__CH_ST], 0.012f); v[SF__CH_BT] = sf__soft_floor(v[SF__CH_BT], 0.012f);
        break;
    default:
        v[SF__AP_TAPER] = sf__soft_floor(v[SF__AP_TAPER], 0.1f); v[SF__AP_FLAT] = sf__soft_floor(v[SF__AP_FLAT], 0.4f);
        v[SF__AP_THICK] = sf__soft_floor(v[SF__AP_THICK], 0.04f); v[SF__AP_R] = sf__soft_floor(v[SF__AP_R], 0.02f);
        v[SF__AP_FINH] = sf__soft_floor(v[SF__AP_FINH], 0.04f); v[SF__AP_ER] = sf__soft_floor(v[SF__AP_ER], 0.008f);
        v[SF__AP_CHORD] = sf__soft_floor(v[SF__AP_CHORD], 0.06f); v[SF__AP_SPAN] = sf__soft_floor(v[SF__AP_SPAN], 0.3f);
        v[SF__AP_HTS] = sf__soft_floor(v[SF__AP_HTS], 0.08f);
        break;
    }
}

static void sf__shape_run(sf__shape_builder *B, const sf_shape_params *p_in)
{
    sf_shape_params q = *p_in, *p = &q;
    sf__shape_floors(p);
    memset(B->parts, 0, sizeof *B->parts);
    B->nv = B->nf = 0;
    switch (p->category) {
    case SF_SHAPE_CAR: sf__build_car(B, p); break;
    case SF_SHAPE_SHOE: sf__build_shoe(B, p); break;
    case SF_SHAPE_CHAIR: sf__build_chair(B, p); break;
    default: sf__build_airplane(B, p); break;
    }
}

SFDEF sf_result sf_shape_build(sf_context *ctx, const sf_shape_params *p, sf_mesh *out, sf_shape_parts *parts)
{
    sf__shape_builder B;
    sf_shape_parts local;
    int j, n;
    sf_result r;
    if (!p || !out) return sf_error(ctx, SF_ERR_INVALID, "shape build: NULL argument");
    n = sf_shape_n_params(p->category);
    if (!n) return sf_error(ctx, SF_ERR_RANGE, "shape build: category %d is not one of the %d", p->category, SF_SHAPE_CATEGORY_COUNT);
    if (p->variant < 0 || p->variant >= SF_SHAPE_VARIANTS)
        return sf_error(ctx, SF_ERR_RANGE, "shape build: variant %d is not in [0, %d)", p->variant, SF_SHAPE_VARIANTS);
    for (j = 0; j < n; j++)
        if (!(p->value[j] == p->value[j]) || fabsf(p->value[j]) > 100)
            return sf_error(ctx, SF_ERR_RANGE, "shape build: %s %s is %g", sf_shape_category_name(p->category),
                            sf_shape_param_name(p->category, j), (double)p->value[j]);
    if (!parts) parts = &local;
    memset(&B, 0, sizeof B);
    B.parts = parts;
    sf__shape_run(&B, p);              /* counting pass */
    if (!out->positions || !out->faces || out->n_vertices != B.nv || out->n_faces != B.nf) {
        int normals = out->normals != NULL;
        sf_mesh_free(out);
        if ((r = sf_mesh_alloc(ctx, out, B.nv, B.nf, normals, 0)) != SF_OK) return r;
    }
    SF_FREE(out->colors);               /* another shape's colors would not belong to this one */
    out->colors = NULL;
    B.m = out;
    sf__shape_run(&B, p);
    if (out->normals) return sf_mesh_compute_normals(ctx, out);
    return SF_OK;
}


/* --- the flow dataset ------------------------------------------------------------------------- */
SFDEF const char *sf_flow_data_type_name(int type)
{
    switch (type) { case SF_FLOW_DATA_MESH: return "mesh"; case SF_FLOW_DATA_POINTS: return "points"; case SF_FLOW_DATA_SCAN: return "scan"; default: return NULL; }
}
SFDEF const char *sf_flow_split_name(int split)
{
    switch (split) { case SF_FLOW_SPLIT_TRAIN: return "train"; case SF_FLOW_SPLIT_VAL: return "val"; case SF_FLOW_SPLIT_TEST: return "test"; default: return NULL; }
}


SFDEF int sf_flow_split_of(uint64_t seed, int category, int n_shapes, int shape_id)
{
    /* the shape's rank in a seeded permutation, without building it: sort by a keyed hash */
    uint64_t key = sf__mix64(seed ^ sf__mix64((uint64_t)category * 1000003u + (uint64_t)shape_id));
    int i, rank = 0, n_test, n_val;
    if (n_shapes <= 0 || shape_id < 0 || shape_id >= n_shapes) return -1;
    for (i = 0; i < n_shapes; i++) {
        uint64_t k = sf__mix64(seed ^ sf__mix64((uint64_t)category * 1000003u + (uint64_t)i));
        if (k < key || (k == key && i < shape_id)) rank++;
    }
    n_test = (n_shapes + 2) / 5;                      /* 20%, rounded */
    n_val = (n_shapes - n_test + 5) / 10;             /* 10% of the rest */
    if (rank < n_test) return SF_FLOW_SPLIT_TEST;
    if (rank < n_test + n_val) return SF_FLOW_SPLIT_VAL;
    return SF_FLOW_SPLIT_TRAIN;
}

typedef struct sf__split_key { uint64_t key; int32_t id; } sf__split_key;
static int sf__split_key_cmp(const void *a, const void *b)
{
    const sf__split_key *x = (const sf__split_key *)a, *y = (const sf__split_key *)b;
    if (x->key != y->key) return x->key < y->key ? -1 : 1;
    return x->id < y->id ? -1 : x->id > y->id;
}

SFDEF sf_result sf_flow_splits(sf_context *ctx, uint64_t seed, int category, int n_shapes, int32_t *split)
{
    sf__split_key *k;
    int i, n_test, n_val;
    if (n_shapes <= 0 || !split) return sf_error(ctx, SF_ERR_INVALID, "flow splits: %d shapes", n_shapes);
    if (!(k = (sf__split_key *)sf__alloc(ctx, (size_t)n_shapes, sizeof *k))) return SF_ERR_NOMEM;
    for (i = 0; i < n_shapes; i++) {
        k[i].key = sf__mix64(seed ^ sf__mix64((uint64_t)category * 1000003u + (uint64_t)i));
        k[i].id = i;
    }
    qsort(k, (size_t)n_shapes, sizeof *k, sf__split_key_cmp);     /* the same order as the ranks above */
    n_test = (n_shapes + 2) / 5;
    n_val = (n_shapes - n_test + 5) / 10;
    for (i = 0; i < n_shapes; i++)
        split[k[i].id] = i < n_test ? SF_FLOW_SPLIT_TEST : i < n_test + n_val ? SF_FLOW_SPLIT_VAL : SF_FLOW_SPLIT_TRAIN;
    SF_FREE(k);
    return SF_OK;
}

SFDEF sf_result sf_flow_base_shape(sf_context *ctx, uint64_t seed, int category, int shape_id, sf_shape_params *out)
{
    sf_rng rng;
    sf_rng_seed(&rng, sf__mix64(seed ^ sf__mix64((uint64_t)category * 1000003u + (uint64_t)shape_id)), 17);
    return sf_shape_sample(ctx, category, &rng, out);
}

static uint16_t sf__float_to_half(float f)   /* round to nearest even; overflow to infinity */
{
    uint32_t u, sign, e, m;
    memcpy(&u, &f, 4);
    sign = (u >> 16) & 0x8000u;
    e = (u >> 23) & 0xFF;
    m = u & 0x7FFFFFu;
    if (e == 0xFF) return (uint16_t)(sign | 0x7C00u | (m ? 0x200u : 0));
    if (e > 142) return (uint16_t)(sign | 0x7C00u);
    if (e < 113) {                                     /* subnormal half, or zero */
        uint32_t shift, hm, rest, half;
        if (e < 102) return (uint16_t)sign;
        m |= 0x800000u;
        shift = 126 - e;                               /* 14 .. 24 */
        hm = m >> shift; rest = m & ((1u << shift) - 1); half = 1u << (shift - 1);
        if (rest > half || (rest == half && (hm & 1))) hm++;
        return (uint16_t)(sign | hm);
    }
    {
        uint32_t h = ((e - 112) << 10) | (m >> 13), rest = m & 0x1FFFu;
        if (rest > 0x1000u || (rest == 0x1000u && (h & 1))) h++;   /* may carry into the exponent: right */
        return (uint16_t)(sign | h);
    }
}

static void sf__pack_bits(const unsigned char *occ, size_t n, unsigned char *bits)
{
    size_t i;
    memset(bits, 0, (n + 7) / 8);
    for (i = 0; i < n; i++) if (occ[i]) bits[i >> 3] |= (unsigned char)(1u << (i & 7));
}

SFDEF void sf_flow_samples_free(sf_flow_samples *s)
{
    if (!s) return;
    SF_FREE(s->occupancy); SF_FREE(s->occupancy_index); SF_FREE(s->intention); SF_FREE(s->flow_index); SF_FREE(s->transform); SF_FREE(s->info);
    SF_FREE(s->eval_residual); SF_FREE(s->eval_offset); SF_FREE(s->eval_src); SF_FREE(s->eval_dst);
    SF_FREE(s->flow_mask); SF_FREE(s->flow_offset); SF_FREE(s->flow_values); SF_FREE(s->fit_rms); SF_FREE(s->step_mean);
    memset(s, 0, sizeof *s);
}

static int sf__realloc_to(sf_context *ctx, void **p, size_t count, size_t elem)
{
    void *q;
    if (count > SIZE_MAX / elem) { sf_error(ctx, SF_ERR_NOMEM, "flow samples: size overflows"); return 0; }
    q = SF_REALLOC(*p, count * elem > 0 ? count * elem : 1);
    if (!q) { sf_error(ctx, SF_ERR_NOMEM, "flow samples: out of memory for %lu bytes", (unsigned long)(count * elem)); return 0; }
    *p = q;
    return 1;
}

/* the next capacity: doubled from the old one (or `first`) until it holds need */
static size_t sf__next_cap(size_t cap, size_t need, size_t first)
{
    size_t c = cap ? cap : first;
    while (c < need) c *= 2;
    return c;
}

/* Room for n samples, n_occ inputs, n_flows flows, n_eval evaluation points and n_values flow
   value rows (each array grown by doubling, so a long run of appends reallocates rarely): the
   one place that knows which arrays go with which count. */
static int sf__samples_grow(sf_context *ctx, sf_flow_samples *s, size_t n, size_t n_occ, size_t n_flows, size_t n_eval,
                            size_t n_values)
{
    size_t nb = (size_t)s->res * s->res * s->res / 8, c;
    if (n > s->cap) {
        c = sf__next_cap(s->cap, n, 256);
        if (!sf__realloc_to(ctx, (void **)&s->intention, c, 5 * sizeof(float)) ||
            !sf__realloc_to(ctx, (void **)&s->occupancy_index, c, sizeof(int32_t)) ||
            !sf__realloc_to(ctx, (void **)&s->flow_index, c, sizeof(int32_t)) ||
            !sf__realloc_to(ctx, (void **)&s->transform, c, 4 * sizeof(int32_t)) ||
            !sf__realloc_to(ctx, (void **)&s->info, c, 7 * sizeof(int32_t)) ||
            !sf__realloc_to(ctx, (void **)&s->eval_residual, c, sizeof(float)) ||
            !sf__realloc_to(ctx, (void **)&s->eval_offset, c + 1, sizeof(int64_t))) return 0;
        s->cap = c;
    }
    if (n_occ > s->cap_occupancy) {
        c = sf__next_cap(s->cap_occupancy, n_occ, 256);
        if (!sf__realloc_to(ctx, (void **)&s->occupancy, c, nb)) return 0;
        s->cap_occupancy = c;
    }
    if (n_flows > s->cap_flows) {
        c = sf__next_cap(s->cap_flows, n_flows, 64);
        if (!sf__realloc_to(ctx, (void **)&s->flow_mask, c, nb) || !sf__realloc_to(ctx, (void **)&s->fit_rms, c, sizeof(float)) ||
            !sf__realloc_to(ctx, (void **)&s->step_mean, c, sizeof(float)) ||
            !sf__realloc_to(ctx, (void **)&s->flow_offset, c + 1, sizeof(int64_t))) return 0;
        s->cap_flows = c;
    }
    if (n_eval > s->cap_eval) {
        c = sf__next_cap(s->cap_eval, n_eval, 4096);
        if (!sf__realloc_to(ctx, (void **)&s->eval_src, c, 3 * sizeof(float)) ||
            !sf__realloc_to(ctx, (void **)&s->eval_dst, c, 3 * sizeof(float))) return 0;
        s->cap_eval = c;
    }
    if (n_values > s->cap_values) {
        c = sf__next_cap(s->cap_values, n_values, 65536);
        if (!sf__realloc_to(ctx, (void **)&s->flow_values, c, 3 * sizeof(uint16_t))) return 0;
        s->cap_values = c;
    }
    if (s->n == 0 && s->eval_offset) s->eval_offset[0] = 0;
    if (s->n_flows == 0 && s->flow_offset) s->flow_offset[0] = 0;
    return 1;
}

SFDEF sf_result sf_flow_samples_append(sf_context *ctx, sf_flow_samples *dst, const sf_flow_samples *src)
{
    size_t nb, i, n, nf, no, ne, nvals;
    if (!dst || !src) return sf_error(ctx, SF_ERR_INVALID, "flow samples append: NULL");
    if (src->n == 0 && src->n_flows == 0) return SF_OK;
    if (dst->n == 0 && dst->n_flows == 0) { dst->res = src->res; dst->category = src->category; dst->split = src->split; }
    else if (dst->res != src->res || dst->category != src->category || dst->split != src->split)
        return sf_error(ctx, SF_ERR_INVALID, "flow samples append: (%s, %s, R %d) onto (%s, %s, R %d)", sf_shape_category_name(src->category),
                        sf_flow_split_name(src->split), src->res, sf_shape_category_name(dst->category), sf_flow_split_name(dst->split), dst->res);
    nb = (size_t)src->res * src->res * src->res / 8;
    n = (size_t)dst->n + (size_t)src->n; nf = (size_t)dst->n_flows + (size_t)src->n_flows; no = (size_t)dst->n_occupancy + (size_t)src->n_occupancy;
    ne = dst->n_eval + src->n_eval; nvals = dst->n_values + src->n_values;
    if (n > 0x7FFFFFFF || nf > 0x7FFFFFFF || no > 0x7FFFFFFF) return sf_error(ctx, SF_ERR_RANGE, "flow samples append: too many samples");
    if (!sf__samples_grow(ctx, dst, n, no, nf, ne, nvals)) return SF_ERR_NOMEM;
    memcpy(dst->intention + 5 * (size_t)dst->n, src->intention, 5 * sizeof(float) * (size_t)src->n);
    memcpy(dst->transform + 4 * (size_t)dst->n, src->transform, 4 * sizeof(int32_t) * (size_t)src->n);
    memcpy(dst->info + 7 * (size_t)dst->n, src->info, 7 * sizeof(int32_t) * (size_t)src->n);
    memcpy(dst->eval_residual + dst->n, src->eval_residual, sizeof(float) * (size_t)src->n);
    for (i = 0; i < (size_t)src->n; i++) {
        dst->occupancy_index[dst->n + i] = src->occupancy_index[i] + dst->n_occupancy;
        dst->flow_index[dst->n + i] = src->flow_index[i] + dst->n_flows;
        dst->eval_offset[dst->n + i + 1] = src->eval_offset[i + 1] + (int64_t)dst->n_eval;
    }
    memcpy(dst->occupancy + nb * (size_t)dst->n_occupancy, src->occupancy, nb * (size_t)src->n_occupancy);
    memcpy(dst->flow_mask + nb * (size_t)dst->n_flows, src->flow_mask, nb * (size_t)src->n_flows);
    memcpy(dst->fit_rms + dst->n_flows, src->fit_rms, sizeof(float) * (size_t)src->n_flows);
    memcpy(dst->step_mean + dst->n_flows, src->step_mean, sizeof(float) * (size_t)src->n_flows);
    for (i = 0; i < (size_t)src->n_flows; i++) dst->flow_offset[dst->n_flows + i + 1] = src->flow_offset[i + 1] + (int64_t)dst->n_values;
    if (src->n_eval) {
        memcpy(dst->eval_src + 3 * dst->n_eval, src->eval_src, 3 * sizeof(float) * src->n_eval);
        memcpy(dst->eval_dst + 3 * dst->n_eval, src->eval_dst, 3 * sizeof(float) * src->n_eval);
    }
    if (src->n_values) memcpy(dst->flow_values + 3 * dst->n_values, src->flow_values, 3 * sizeof(uint16_t) * src->n_values);
    dst->n = (int)n; dst->n_flows = (int)nf; dst->n_occupancy = (int)no; dst->n_eval = ne; dst->n_values = nvals;
    return SF_OK;
}

/* room for one more sample (and its eval points) */
static int sf__samples_reserve(sf_context *ctx, sf_flow_samples *s, size_t n_eval_more)
{
    return sf__samples_grow(ctx, s, (size_t)s->n + 1, (size_t)s->n_occupancy + 1, (size_t)s->n_flows, s->n_eval + n_eval_more,
                            s->n_values);
}

/* one input of a level: its points (face, barycentric, place) and its packed occupancy */
typedef struct sf__flow_view {
    int n;                       /* eval points */
    int32_t *face; float *bary, *pts;
    int n_all;                   /* scans: every hit (the input), of which the first n are the eval points */
    int32_t *face_all; float *pts_all;
    unsigned char *bits;
    int ok;
    int row;                     /* its occupancy row in the samples, -1 until stored */
} sf__flow_view;

typedef struct sf__flow_work {
    sf_context *ctx;
    const sf_flow_data_options *o;
    sf_mesh meshes[SF_FLOW_LEVELS];
    sf_shape_parts parts;
    sf_cube cube;
    sf_camera cams[32];
    sf__flow_view views[SF_FLOW_LEVELS][SF_FLOW_DATA_TYPE_COUNT];
    sf_voxel_grid grid;
    sf_flow_field flow;
    float *gridf, *gridf2;       /* (R^3 x 3) each */
    unsigned char *bits;         /* one packed grid */
    float *fit_src, *fit_dst, *tmp_pts;
    int32_t *fit_face; float *fit_bary; sf_surface_sample *smp;
    int32_t *tmp_face;
    sf_rng rng;
} sf__flow_work;

static void sf__flow_view_free(sf__flow_view *v)
{
    SF_FREE(v->face); SF_FREE(v->bary); SF_FREE(v->pts); SF_FREE(v->face_all); SF_FREE(v->pts_all); SF_FREE(v->bits);
    memset(v, 0, sizeof *v);
}

static sf_result sf__flow_voxelize_points(sf__flow_work *W, const float *pts, int n, unsigned char *bits)
{
    sf_voxelize_options vo;
    sf_result r;
    int R = W->o->res;
    memset(&vo, 0, sizeof vo);
    vo.res = R; vo.use_cube = 1; vo.cube = W->cube;
    if (n == 0) { memset(bits, 0, (size_t)R * R * R / 8); return SF_OK; }
    sf_voxel_grid_free(&W->grid);
    if ((r = sf_voxelize_points(W->ctx, pts, n, &vo, &W->grid, NULL)) != SF_OK) return r;
    sf__pack_bits(W->grid.occ, (size_t)R * R * R, bits);
    return SF_OK;
}

/* the mesh voxelized without the faces [skip_lo, skip_hi) */
static sf_result sf__flow_voxelize_mesh(sf__flow_work *W, const sf_mesh *m, int skip_lo, int skip_hi, unsigned char *bits)
{
    sf_voxelize_options vo;
    sf_mesh view = *m;
    sf_result r;
    int R = W->o->res;
    memset(&vo, 0, sizeof vo);
    vo.res = R; vo.use_cube = 1; vo.cube = W->cube;
    if (skip_hi > skip_lo) {
        memcpy(W->tmp_face, m->faces, sizeof(int32_t) * 3 * (size_t)skip_lo);
        memcpy(W->tmp_face + 3 * (size_t)skip_lo, m->faces + 3 * (size_t)skip_hi, sizeof(int32_t) * 3 * (size_t)(m->n_faces - skip_hi));
        view.faces = W->tmp_face;
        view.n_faces = m->n_faces - (skip_hi - skip_lo);
    }
    view.normals = NULL; view.colors = NULL;
    sf_voxel_grid_free(&W->grid);
    if ((r = sf_voxelize_mesh(W->ctx, &view, &vo, &W->grid)) != SF_OK) return r;
    sf__pack_bits(W->grid.occ, (size_t)R * R * R, bits);
    return SF_OK;
}

static sf_result sf__flow_make_view(sf__flow_work *W, int level, int type)
{
    sf__flow_view *v = &W->views[level][type];
    const sf_mesh *m = &W->meshes[level];
    int np = W->o->n_points, i, R = W->o->res;
    size_t nb = (size_t)R * R * R / 8;
    sf_result r;
    sf__flow_view_free(v);
    v->bits = (unsigned char *)sf__alloc(W->ctx, nb, 1);
    v->face = (int32_t *)sf__alloc(W->ctx, (size_t)np, sizeof(int32_t));
    v->bary = (float *)sf__alloc(W->ctx, 3 * (size_t)np, sizeof(float));
    v->pts = (float *)sf__alloc(W->ctx, 3 * (size_t)np, sizeof(float));
    if (!v->bits || !v->face || !v->bary || !v->pts) return SF_ERR_NOMEM;
    if (type != SF_FLOW_DATA_SCAN) {
        if ((r = sf_mesh_sample_surface(W->ctx, m, np, &W->rng, W->smp)) != SF_OK) return r;
        for (i = 0; i < np; i++) {
            v->face[i] = W->smp[i].face;
            memcpy(v->bary + 3 * i, W->smp[i].bary, 3 * sizeof(float));
            memcpy(v->pts + 3 * i, W->smp[i].point, 3 * sizeof(float));
        }
        v->n = np;
        if (type == SF_FLOW_DATA_MESH) r = sf__flow_voxelize_mesh(W, m, 0, 0, v->bits);
        else r = sf__flow_voxelize_points(W, v->pts, np, v->bits);
        if (r != SF_OK) return r;
    } else {
        sf_bvh bvh;
        sf_scan scan;
        sf_scan_options so;
        int cam = (int)sf_rng_below(&W->rng, (uint32_t)W->o->n_cameras), k;
        memset(&bvh, 0, sizeof bvh); memset(&scan, 0, sizeof scan); memset(&so, 0, sizeof so);
        so.camera = W->cams[cam];
        so.stride = W->o->scan_stride;
        if ((r = sf_bvh_build(W->ctx, m, &bvh)) != SF_OK) return r;
        r = sf_depth_scan(W->ctx, &bvh, m, &so, &scan);
        sf_bvh_free(&bvh);
        if (r != SF_OK) return r;
        v->n_all = scan.n_points;
        v->face_all = (int32_t *)sf__alloc(W->ctx, (size_t)(scan.n_points ? scan.n_points : 1), sizeof(int32_t));
        v->pts_all = (float *)sf__alloc(W->ctx, 3 * (size_t)(scan.n_points ? scan.n_points : 1), sizeof(float));
        if (!v->face_all || !v->pts_all) { sf_scan_free(&scan); return SF_ERR_NOMEM; }
        memcpy(v->face_all, scan.face, sizeof(int32_t) * (size_t)scan.n_points);
        memcpy(v->pts_all, scan.points, 3 * sizeof(float) * (size_t)scan.n_points);
        /* eval points: a seeded subset of at most n_points hits (partial Fisher-Yates on an index list) */
        {
            int32_t *idx = W->tmp_face, n = scan.n_points, take = n < np ? n : np;
            for (i = 0; i < n; i++) idx[i] = i;
            for (i = 0; i < take; i++) {
                int j = i + (int)sf_rng_below(&W->rng, (uint32_t)(n - i));
                int32_t t = idx[i]; idx[i] = idx[j]; idx[j] = t;
                v->face[i] = scan.face[idx[i]];
                for (k = 0; k < 3; k++) { v->bary[3 * i + k] = scan.bary[3 * (size_t)idx[i] + k]; v->pts[3 * i + k] = scan.points[3 * (size_t)idx[i] + k]; }
            }
            v->n = take;
        }
        r = sf__flow_voxelize_points(W, scan.points, scan.n_points, v->bits);
        sf_scan_free(&scan);
        if (r != SF_OK) return r;
    }
    v->ok = v->n > 0;
    v->row = -1;
    return SF_OK;
}

static sf_result sf__samples_add_flow(sf__flow_work *W, sf_flow_samples *s, const sf_ffd_fit_report *rep, double step_mean)
{
    int R = W->o->res;
    size_t nv = (size_t)R * R * R, nb = nv / 8, i, active = 0;
    unsigned char *mask;
    if (!sf__samples_grow(W->ctx, s, (size_t)s->n, (size_t)s->n_occupancy, (size_t)s->n_flows + 1, s->n_eval, s->n_values))
        return SF_ERR_NOMEM;
    mask = s->flow_mask + nb * (size_t)s->n_flows;
    memset(mask, 0, nb);
    for (i = 0; i < nv; i++) {
        const float *v = W->flow.v + 3 * i;
        if (v[0] != 0 || v[1] != 0 || v[2] != 0) { mask[i >> 3] |= (unsigned char)(1u << (i & 7)); active++; }
    }
    if (!sf__samples_grow(W->ctx, s, (size_t)s->n, (size_t)s->n_occupancy, (size_t)s->n_flows + 1, s->n_eval, s->n_values + active))
        return SF_ERR_NOMEM;
    for (i = 0; i < nv; i++)
        if (mask[i >> 3] & (1u << (i & 7))) {
            uint16_t *d = s->flow_values + 3 * s->n_values++;
            d[0] = sf__float_to_half(W->flow.v[3 * i]); d[1] = sf__float_to_half(W->flow.v[3 * i + 1]); d[2] = sf__float_to_half(W->flow.v[3 * i + 2]);
        }
    s->fit_rms[s->n_flows] = (float)rep->rms_residual;
    s->step_mean[s->n_flows] = (float)step_mean;
    s->n_flows++;
    s->flow_offset[s->n_flows] = (int64_t)s->n_values;
    return SF_OK;
}

/* the bounding box of the set voxels of a (R^3) 0/1 float grid; returns 0 when empty */
static int sf__grid_bbox(int R, const float *g, int stride, int lo[3], int hi[3])
{
    int a, b, c, any = 0;
    for (a = 0; a < 3; a++) { lo[a] = R; hi[a] = -1; }
    for (a = 0; a < R; a++) for (b = 0; b < R; b++) for (c = 0; c < R; c++) {
        const float *p = g + (size_t)stride * (((size_t)a * R + b) * R + c);
        int k, set = 0;
        for (k = 0; k < stride; k++) set |= p[k] != 0;
        if (!set) continue;
        any = 1;
        if (a < lo[0]) lo[0] = a;
        if (a > hi[0]) hi[0] = a;
        if (b < lo[1]) lo[1] = b;
        if (b > hi[1]) hi[1] = b;
        if (c < lo[2]) lo[2] = c;
        if (c > hi[2]) hi[2] = c;
    }
    return any;
}

SFDEF void sf_grid_move(int res, int channels, const float *in, int quarter_turns, const int shift[3], float *out)
{
    int R = res, C = channels, a, b, c, k, q = ((quarter_turns % 4) + 4) % 4;
    size_t n = (size_t)R * R * R;
    memset(out, 0, sizeof(float) * n * (size_t)C);
    for (a = 0; a < R; a++) for (b = 0; b < R; b++) for (c = 0; c < R; c++) {
        const float *src = in + (size_t)C * (((size_t)a * R + b) * R + c);
        int x = a, z = c, t, na, nb, nc;
        float v[3] = {0, 0, 0};
        for (k = 0; k < C && k < 3; k++) v[k] = src[k];
        for (t = 0; t < q; t++) {          /* (x, z) -> (z, R - 1 - x); vector (vx, vz) -> (vz, -vx) */
            int nx = z, nz = R - 1 - x;
            x = nx; z = nz;
            if (C == 3) { float vx = v[0]; v[0] = v[2]; v[2] = -vx; }
        }
        na = x + shift[0]; nb = b + shift[1]; nc = z + shift[2];
        if (na < 0 || na >= R || nb < 0 || nb >= R || nc < 0 || nc >= R) continue;
        {
            float *dst = out + (size_t)C * (((size_t)na * R + nb) * R + nc);
            if (C == 3) { dst[0] = v[0]; dst[1] = v[1]; dst[2] = v[2]; }
            else for (k = 0; k < C; k++) dst[k] = src[k];
        }
    }
}

static void sf__unpack_bits_f(const unsigned char *bits, size_t n, float *out)
{
    size_t i;
    for (i = 0; i < n; i++) out[i] = (bits[i >> 3] >> (i & 7)) & 1 ? 1.0f : 0.0f;
}

/* bits: a new occupancy row, or NULL to share row `row` */
static sf_result sf__samples_push(sf__flow_work *W, sf_flow_samples *s, const unsigned char *bits, int row, int attribute,
                                  int level, int dir, int type, int aug, const int32_t tr[4], const sf__flow_view *eval_view,
                                  const sf_mesh *dst_mesh, int shape_id)
{
    int R = W->o->res, k, ne = 0;
    size_t nb = (size_t)R * R * R / 8;
    sf_result r;
    if (eval_view) {
        ne = eval_view->n;
        if (s->split == SF_FLOW_SPLIT_TRAIN) ne = W->o->n_train_eval < 0 ? 0 : ne < W->o->n_train_eval ? ne : W->o->n_train_eval;
    }
    if (!sf__samples_reserve(W->ctx, s, (size_t)ne)) return SF_ERR_NOMEM;
    if (bits) {
        memcpy(s->occupancy + nb * (size_t)s->n_occupancy, bits, nb);
        row = s->n_occupancy++;
    }
    s->occupancy_index[s->n] = row;
    for (k = 0; k < 5; k++) s->intention[5 * s->n + k] = 0.5f;
    s->intention[5 * s->n + attribute] = dir > 0 ? 1.0f : 0.0f;
    s->flow_index[s->n] = s->n_flows - 1;
    memcpy(s->transform + 4 * s->n, tr, 4 * sizeof(int32_t));
    s->info[7 * s->n + 0] = s->category;
    s->info[7 * s->n + 1] = shape_id;
    s->info[7 * s->n + 2] = attribute;
    s->info[7 * s->n + 3] = level;
    s->info[7 * s->n + 4] = dir;
    s->info[7 * s->n + 5] = type;
    s->info[7 * s->n + 6] = aug;
    s->eval_residual[s->n] = -1;
    if (ne > 0) {
        float *src = s->eval_src + 3 * s->n_eval, *dst = s->eval_dst + 3 * s->n_eval, *fit = W->tmp_pts;
        double sum = 0;
        int i;
        memcpy(src, eval_view->pts, 3 * sizeof(float) * (size_t)ne);
        if ((r = sf_mesh_points_at(W->ctx, dst_mesh, eval_view->face, eval_view->bary, ne, dst)) != SF_OK) return r;
        if ((r = sf_ffd_apply(W->ctx, &W->flow, src, ne, fit)) != SF_OK) return r;
        for (i = 0; i < ne; i++) {
            float dx = fit[3 * i] - dst[3 * i], dy = fit[3 * i + 1] - dst[3 * i + 1], dz = fit[3 * i + 2] - dst[3 * i + 2];
            sum += sqrt((double)dx * dx + (double)dy * dy + (double)dz * dz);
        }
        s->eval_residual[s->n] = (float)(sum / ne);
        s->n_eval += (size_t)ne;
    }
    s->n++;
    s->eval_offset[s->n] = (int64_t)s->n_eval;
    return SF_OK;
}

static sf_result sf__flow_augment(sf__flow_work *W, sf_flow_samples *s, int src_level, int type, int attribute,
                                  int level, int dir, int shape_id)
{
    sf__flow_view *v = &W->views[src_level][type];
    const sf_mesh *m = &W->meshes[src_level];
    int R = W->o->res, kind, k;
    size_t nv = (size_t)R * R * R;
    int32_t tr[4] = {0, 0, 0, 0};
    sf_result r;
    kind = (int)sf_rng_below(&W->rng, type == SF_FLOW_DATA_POINTS ? 3u : 2u);
    if (kind == 0 && W->parts.n_parts < 2) kind = 1;
    if (kind == 0) {                      /* leave one part out of the input, never the largest */
        int largest = 0, p, n_pts = 0, i, total = type == SF_FLOW_DATA_SCAN ? v->n_all : v->n;
        const int32_t *faces = type == SF_FLOW_DATA_SCAN ? v->face_all : v->face;
        const float *pts = type == SF_FLOW_DATA_SCAN ? v->pts_all : v->pts;
        for (p = 1; p < W->parts.n_parts; p++)
            if (W->parts.first_face[p + 1] - W->parts.first_face[p] > W->parts.first_face[largest + 1] - W->parts.first_face[largest]) largest = p;
        p = (int)sf_rng_below(&W->rng, (uint32_t)(W->parts.n_parts - 1));
        if (p >= largest) p++;
        if (type == SF_FLOW_DATA_MESH) r = sf__flow_voxelize_mesh(W, m, W->parts.first_face[p], W->parts.first_face[p + 1], W->bits);
        else {
            for (i = 0; i < total; i++)
                if (faces[i] < W->parts.first_face[p] || faces[i] >= W->parts.first_face[p + 1]) {
                    memcpy(W->tmp_pts + 3 * (size_t)n_pts, pts + 3 * (size_t)i, 3 * sizeof(float));
                    n_pts++;
                }
            r = sf__flow_voxelize_points(W, W->tmp_pts, n_pts, W->bits);
        }
        if (r != SF_OK) return r;
        return sf__samples_push(W, s, W->bits, -1, attribute, level, dir, type, SF_FLOW_AUG_PART_REMOVED, tr, NULL, NULL, shape_id);
    }
    if (kind == 2) {                      /* jittered point set */
        int i;
        float sd = W->o->jitter * (W->cube.hi[0] - W->cube.lo[0]);
        for (i = 0; i < 3 * v->n; i++) W->tmp_pts[i] = v->pts[i] + sd * sf_rng_normal(&W->rng);
        if ((r = sf__flow_voxelize_points(W, W->tmp_pts, v->n, W->bits)) != SF_OK) return r;
        return sf__samples_push(W, s, W->bits, -1, attribute, level, dir, type, SF_FLOW_AUG_JITTER, tr, NULL, NULL, shape_id);
    }
    {                                     /* a quarter turn about +y and a whole-voxel shift, exact */
        int zero[3] = {0, 0, 0}, lo[3], hi[3], flo[3], fhi[3], turns = (int)sf_rng_below(&W->rng, 4), limit = R / 8 > 0 ? R / 8 : 1;
        sf__unpack_bits_f(v->bits, nv, W->gridf);
        sf_grid_move(R, 1, W->gridf, turns, zero, W->gridf2);
        if (!sf__grid_bbox(R, W->gridf2, 1, lo, hi)) { lo[0] = lo[1] = lo[2] = 0; hi[0] = hi[1] = hi[2] = R - 1; }
        sf_grid_move(R, 3, W->flow.v, turns, zero, W->gridf);
        if (sf__grid_bbox(R, W->gridf, 3, flo, fhi))
            for (k = 0; k < 3; k++) { if (flo[k] < lo[k]) lo[k] = flo[k]; if (fhi[k] > hi[k]) hi[k] = fhi[k]; }
        tr[0] = turns;
        for (k = 0; k < 3; k++) {
            int smin = -lo[k], smax = R - 1 - hi[k];
            if (smin < -limit) smin = -limit;
            if (smax > limit) smax = limit;
            tr[1 + k] = smax >= smin ? smin + (int)sf_rng_below(&W->rng, (uint32_t)(smax - smin + 1)) : 0;
        }
        /* the input is the view's row moved by the same transform, at read time */
        return sf__samples_push(W, s, NULL, v->row, attribute, level, dir, type, SF_FLOW_AUG_MOVED, tr, NULL, NULL, shape_id);
    }
}

static void sf__flow_work_free(sf__flow_work *W)
{
    int l, t;
    for (l = 0; l < SF_FLOW_LEVELS; l++) {
        sf_mesh_free(&W->meshes[l]);
        for (t = 0; t < SF_FLOW_DATA_TYPE_COUNT; t++) sf__flow_view_free(&W->views[l][t]);
    }
    sf_voxel_grid_free(&W->grid);
    sf_flow_field_free(&W->flow);
    SF_FREE(W->gridf); SF_FREE(W->gridf2); SF_FREE(W->bits); SF_FREE(W->fit_src); SF_FREE(W->fit_dst); SF_FREE(W->tmp_pts);
    SF_FREE(W->fit_face); SF_FREE(W->fit_bary); SF_FREE(W->smp); SF_FREE(W->tmp_face);
}

SFDEF sf_result sf_flow_data_options_resolve(sf_context *ctx, const sf_flow_data_options *in, sf_flow_data_options *o)
{
    sf_flow_data_options given;
    memset(&given, 0, sizeof given);
    if (in) given = *in;            /* in may be o */
    *o = given;
    if (o->res == 0) o->res = 32;
    if (o->res < 2 || o->res > 128 || o->res % 2) return sf_error(ctx, SF_ERR_RANGE, "flow data: res %d (an even number in [2, 128])", o->res);
    if (o->types == 0) o->types = 7;
    if (o->types & ~7) return sf_error(ctx, SF_ERR_RANGE, "flow data: types mask %d (bits 0..2: mesh, points, scan)", o->types);
    if (o->augment < 0 || o->augment > 64) return sf_error(ctx, SF_ERR_RANGE, "flow data: augment %d (0..64)", o->augment);
    if (o->n_points == 0) o->n_points = 2048;
    if (o->n_fit_points == 0) o->n_fit_points = 4096;
    /* Eq. 2 alone is under-determined at 32^3 (12k unknowns for 4096 points x 3): the points fit
       to 0.3% of the cube edge but lattice vertices that few points graze take values up to 2
       cube edges, and fresh points on the same surface miss by 0.4%. A little smoothness fixes
       both (car, sporty step: fresh-point error 0.43 -> 0.18 x 10^-2, largest value 2.5 -> 0.09)
       and cuts the CG iterations from ~500 to ~35. */
    if (o->fit.smoothness == 0) o->fit.smoothness = 0.03;
    else if (o->fit.smoothness < 0) o->fit.smoothness = 0;
    if (o->n_train_eval == 0) o->n_train_eval = 256;
    if (o->n_cameras == 0) o->n_cameras = 6;
    if (o->scan_stride == 0) o->scan_stride = 4;
    if (o->jitter == 0) o->jitter = 0.004f;
    if (o->n_shapes == 0) o->n_shapes = 400;
    if (o->n_points < 1 || o->n_points > (1 << 20) || o->n_fit_points < 1 || o->n_fit_points > (1 << 20))
        return sf_error(ctx, SF_ERR_RANGE, "flow data: n_points %d / n_fit_points %d (1..2^20)", o->n_points, o->n_fit_points);
    if (o->n_cameras < 1 || o->n_cameras > 32) return sf_error(ctx, SF_ERR_RANGE, "flow data: n_cameras %d (1..32)", o->n_cameras);
    if (o->scan_stride < 1 || o->scan_stride > 64) return sf_error(ctx, SF_ERR_RANGE, "flow data: scan_stride %d (1..64)", o->scan_stride);
    if (!(o->jitter >= 0 && o->jitter < 0.1f)) return sf_error(ctx, SF_ERR_RANGE, "flow data: jitter %g (0..0.1)", (double)o->jitter);
    if (o->n_shapes < 1) return sf_error(ctx, SF_ERR_RANGE, "flow data: n_shapes %d", o->n_shapes);
    if ((int)o->basis != SF_FFD_BSPLINE && (int)o->basis != SF_FFD_BERNSTEIN) return sf_error(ctx, SF_ERR_RANGE, "flow data: basis %d", (int)o->basis);
    return SF_OK;
}

SFDEF sf_result sf_flow_samples_add_shape(sf_context *ctx, sf_flow_samples *s, const sf_flow_data_options *opts,
                                          int category, int shape_id)
{
    sf_flow_data_options o;
    sf__flow_work W;
    sf_shape_params base, lv;
    int a, l, t, step, dir, i, split, R, max_scan;
    size_t nv;
    sf_result r;
    if (!s) return sf_error(ctx, SF_ERR_INVALID, "flow samples: NULL");
    if ((r = sf_flow_data_options_resolve(ctx, opts, &o)) != SF_OK) return r;
    if (category < 0 || category >= SF_SHAPE_CATEGORY_COUNT) return sf_error(ctx, SF_ERR_RANGE, "flow samples: category %d", category);
    if (shape_id < 0 || shape_id >= o.n_shapes) return sf_error(ctx, SF_ERR_RANGE, "flow samples: shape %d of %d", shape_id, o.n_shapes);
    split = sf_flow_split_of(o.seed, category, o.n_shapes, shape_id);
    if (s->n || s->n_flows) {
        if (s->res != o.res || s->category != category || s->split != split)
            return sf_error(ctx, SF_ERR_INVALID, "flow samples: shape %d (%s, %s, R %d) does not join samples of (%s, %s, R %d)", shape_id,
                            sf_shape_category_name(category), sf_flow_split_name(split), o.res,
                            sf_shape_category_name(s->category), sf_flow_split_name(s->split), s->res);
    } else { s->res = o.res; s->category = category; s->split = split; }
    R = o.res;
    nv = (size_t)R * R * R;
    memset(&W, 0, sizeof W);
    W.ctx = ctx; W.o = &o;
    sf_shape_category_cube(category, &W.cube);
    sf_rng_seed(&W.rng, sf__mix64(o.seed ^ sf__mix64((uint64_t)category * 1000003u + (uint64_t)shape_id)), 29);
    if ((r = sf_flow_base_shape(ctx, o.seed, category, shape_id, &base)) != SF_OK) return r;
    for (i = 0; i < o.n_cameras; i++) sf_camera_around(&W.cube, &W.rng, 0, &W.cams[i]);
    max_scan = (640 / o.scan_stride + 1) * (480 / o.scan_stride + 1);
    if ((r = sf_flow_field_alloc(ctx, &W.flow, R, &W.cube, o.basis)) != SF_OK) return r;
    W.gridf = (float *)sf__alloc(ctx, 3 * nv, sizeof(float));
    W.gridf2 = (float *)sf__alloc(ctx, 3 * nv, sizeof(float));
    W.bits = (unsigned char *)sf__alloc(ctx, nv / 8, 1);
    W.fit_src = (float *)sf__alloc(ctx, 3 * (size_t)o.n_fit_points, sizeof(float));
    W.fit_dst = (float *)sf__alloc(ctx, 3 * (size_t)o.n_fit_points, sizeof(float));
    W.fit_face = (int32_t *)sf__alloc(ctx, (size_t)o.n_fit_points, sizeof(int32_t));
    W.fit_bary = (float *)sf__alloc(ctx, 3 * (size_t)o.n_fit_points, sizeof(float));
    W.smp = (sf_surface_sample *)sf__alloc(ctx, (size_t)(o.n_fit_points > o.n_points ? o.n_fit_points : o.n_points), sizeof(sf_surface_sample));
    W.tmp_pts = (float *)sf__alloc(ctx, 3 * (size_t)(max_scan > o.n_points ? max_scan : o.n_points), sizeof(float));
    r = SF_OK;
    if (!W.gridf || !W.gridf2 || !W.bits || !W.fit_src || !W.fit_dst || !W.fit_face || !W.fit_bary || !W.smp || !W.tmp_pts) r = SF_ERR_NOMEM;
    for (a = 0; a < SF_FLOW_ATTRIBUTES && r == SF_OK; a++) {
        for (l = 0; l < SF_FLOW_LEVELS && r == SF_OK; l++) {
            if ((r = sf_shape_at_level(ctx, &base, a, (float)l, &lv)) != SF_OK) break;
            if ((r = sf_shape_build(ctx, &lv, &W.meshes[l], &W.parts)) != SF_OK) break;
        }
        if (r != SF_OK) break;
        if (!W.tmp_face) {
            size_t need = (size_t)3 * (size_t)W.meshes[0].n_faces;
            if ((size_t)max_scan > need) need = (size_t)max_scan;
            if (!(W.tmp_face = (int32_t *)sf__alloc(ctx, need, sizeof(int32_t)))) { r = SF_ERR_NOMEM; break; }
        }
        for (l = 0; l < SF_FLOW_LEVELS && r == SF_OK; l++)
            for (t = 0; t < SF_FLOW_DATA_TYPE_COUNT && r == SF_OK; t++)
                if (o.types & (1 << t)) r = sf__flow_make_view(&W, l, t);
        for (step = 0; step + 1 < SF_FLOW_LEVELS && r == SF_OK; step++)
            for (dir = 1; dir >= -1 && r == SF_OK; dir -= 2) {
                int src = dir > 0 ? step : step + 1, dst = dir > 0 ? step + 1 : step;
                sf_ffd_fit_report rep;
                double step_sum = 0;
                int32_t tr0[4] = {0, 0, 0, 0};
                if ((r = sf_mesh_sample_surface(ctx, &W.meshes[src], o.n_fit_points, &W.rng, W.smp)) != SF_OK) break;
                for (i = 0; i < o.n_fit_points; i++) {
                    W.fit_face[i] = W.smp[i].face;
                    memcpy(W.fit_bary + 3 * i, W.smp[i].bary, 3 * sizeof(float));
                    memcpy(W.fit_src + 3 * i, W.smp[i].point, 3 * sizeof(float));
                }
                if ((r = sf_mesh_points_at(ctx, &W.meshes[dst], W.fit_face, W.fit_bary, o.n_fit_points, W.fit_dst)) != SF_OK) break;
                if ((r = sf_ffd_fit(ctx, &W.flow, W.fit_src, W.fit_dst, o.n_fit_points, &o.fit, &rep)) != SF_OK) break;
                for (i = 0; i < o.n_fit_points; i++) {
                    double dx = W.fit_dst[3 * i] - W.fit_src[3 * i], dy = W.fit_dst[3 * i + 1] - W.fit_src[3 * i + 1], dz = W.fit_dst[3 * i + 2] - W.fit_src[3 * i + 2];
                    step_sum += sqrt(dx * dx + dy * dy + dz * dz);
                }
                if ((r = sf__samples_add_flow(&W, s, &rep, step_sum / o.n_fit_points)) != SF_OK) break;
                for (t = 0; t < SF_FLOW_DATA_TYPE_COUNT && r == SF_OK; t++) {
                    sf__flow_view *v = &W.views[src][t];
                    int k;
                    if (!(o.types & (1 << t)) || !v->ok) continue;
                    r = sf__samples_push(&W, s, v->row < 0 ? v->bits : NULL, v->row, a, src, dir, t, SF_FLOW_AUG_NONE, tr0, v,
                                         &W.meshes[dst], shape_id);
                    if (r == SF_OK && v->row < 0) v->row = s->occupancy_index[s->n - 1];
                    for (k = 0; k < o.augment && r == SF_OK && split != SF_FLOW_SPLIT_TEST; k++)
                        r = sf__flow_augment(&W, s, src, t, a, src, dir, shape_id);
                }
            }
    }
    sf__flow_work_free(&W);
    return r;
}

#define SF__FLOW_SHARD_FORMAT "shapeflow-flow-shard/1"

SFDEF sf_result sf_flow_samples_write_to_func(sf_context *ctx, const sf_flow_samples *s, sf_ffd_basis basis,
                                              sf_write_fn fn, void *user)
{
    sf_st_write_typed it[15];
    int shp[15][2], R, nb, i = 0, n_eval1, n_flow1;
    char res_s[16], lo_s[64], hi_s[64];
    const char *meta[14];
    sf_cube cube;
    int64_t zero = 0;
    if (!s || !fn) return sf_error(ctx, SF_ERR_INVALID, "flow shard: NULL argument");
    if (s->n < 1 || s->n_flows < 1) return sf_error(ctx, SF_ERR_INVALID, "flow shard: no samples to write");
    R = s->res;
    nb = R * R * R / 8;
    n_eval1 = s->n + 1; n_flow1 = s->n_flows + 1;
    memset(it, 0, sizeof it);
#define SF__ITEM(nm, dt, ptr, d0, d1) do { it[i].name = nm; it[i].dtype = dt; it[i].data = ptr; shp[i][0] = d0; shp[i][1] = d1; \
        it[i].ndim = (d1) > 0 ? 2 : 1; it[i].shape = shp[i]; i++; } while (0)
    /* 8-byte types first, then the bytes (multiples of 8), 4-byte types, and float16 last: every
       tensor then starts aligned to its element size */
    SF__ITEM("eval_offset", SF_DTYPE_I64, s->eval_offset ? (const void *)s->eval_offset : (const void *)&zero, n_eval1, 0);
    SF__ITEM("flow_offset", SF_DTYPE_I64, s->flow_offset, n_flow1, 0);
    SF__ITEM("occupancy", SF_DTYPE_U8, s->occupancy, s->n_occupancy, nb);
    SF__ITEM("flow_mask", SF_DTYPE_U8, s->flow_mask, s->n_flows, nb);
    SF__ITEM("intention", SF_DTYPE_F32, s->intention, s->n, 5);
    SF__ITEM("flow_index", SF_DTYPE_I32, s->flow_index, s->n, 0);
    SF__ITEM("occupancy_index", SF_DTYPE_I32, s->occupancy_index, s->n, 0);
    SF__ITEM("transform", SF_DTYPE_I32, s->transform, s->n, 4);
    SF__ITEM("info", SF_DTYPE_I32, s->info, s->n, 7);
    SF__ITEM("eval_residual", SF_DTYPE_F32, s->eval_residual, s->n, 0);
    SF__ITEM("fit_rms", SF_DTYPE_F32, s->fit_rms, s->n_flows, 0);
    SF__ITEM("step_mean", SF_DTYPE_F32, s->step_mean, s->n_flows, 0);
    SF__ITEM("eval_src", SF_DTYPE_F32, s->n_eval ? (const void *)s->eval_src : (const void *)&zero, (int)s->n_eval, 3);
    SF__ITEM("eval_dst", SF_DTYPE_F32, s->n_eval ? (const void *)s->eval_dst : (const void *)&zero, (int)s->n_eval, 3);
    SF__ITEM("flow_values", SF_DTYPE_F16, s->n_values ? (const void *)s->flow_values : (const void *)&zero, (int)s->n_values, 3);
#undef SF__ITEM
    if (s->n_eval > 0x7FFFFFFF || s->n_values > 0x7FFFFFFF) return sf_error(ctx, SF_ERR_RANGE, "flow shard: too many rows for one shard");
    sf_shape_category_cube(s->category, &cube);
    snprintf(res_s, sizeof res_s, "%d", R);
    snprintf(lo_s, sizeof lo_s, "%.9g,%.9g,%.9g", (double)cube.lo[0], (double)cube.lo[1], (double)cube.lo[2]);
    snprintf(hi_s, sizeof hi_s, "%.9g,%.9g,%.9g", (double)cube.hi[0], (double)cube.hi[1], (double)cube.hi[2]);
    meta[0] = "format"; meta[1] = SF__FLOW_SHARD_FORMAT;
    meta[2] = "category"; meta[3] = sf_shape_category_name(s->category);
    meta[4] = "split"; meta[5] = sf_flow_split_name(s->split);
    meta[6] = "res"; meta[7] = res_s;
    meta[8] = "basis"; meta[9] = sf_ffd_basis_name(basis);
    meta[10] = "lo"; meta[11] = lo_s;
    meta[12] = "hi"; meta[13] = hi_s;
    return sf_safetensors_write_typed_to_func(ctx, fn, user, it, i, meta, 7);
}

#ifndef SF_NO_STDIO
typedef struct sf__samples_write_args { const sf_flow_samples *s; sf_ffd_basis basis; } sf__samples_write_args;
static sf_result sf__samples_produce(sf_context *ctx, sf_write_fn fn, void *fn_user, void *user)
{
    const sf__samples_write_args *a = (const sf__samples_write_args *)user;
    return sf_flow_samples_write_to_func(ctx, a->s, a->basis, fn, fn_user);
}
SFDEF sf_result sf_flow_samples_write(sf_context *ctx, const char *path, const sf_flow_samples *s, sf_ffd_basis basis)
{
    sf__samples_write_args a;
    a.s = s; a.basis = basis;
    return sf_write_file_atomic(ctx, path, sf__samples_produce, &a);
}
#endif

static const sf_st_tensor *sf__shard_tensor(sf_context *ctx, const sf_safetensors *st, const char *shard, const char *name,
                                            sf_dtype dt, int ndim, int64_t d0, int64_t d1, sf_result *r)
{
    const sf_st_tensor *t = sf_safetensors_find(st, name);
    if (*r != SF_OK) return NULL;
    if (!t) { *r = sf_error(ctx, SF_ERR_FORMAT, "%s: flow shard lacks the tensor '%s'", shard, name); return NULL; }
    if (t->dtype != dt) { *r = sf_error(ctx, SF_ERR_FORMAT, "%s: tensor '%s' is %s, not %s", shard, name, sf_dtype_name(t->dtype), sf_dtype_name(dt)); return NULL; }
    if (t->ndim != ndim || (d0 >= 0 && t->shape[0] != d0) || (ndim == 2 && d1 >= 0 && t->shape[1] != d1)) {
        *r = sf_error(ctx, SF_ERR_FORMAT, "%s: tensor '%s' has shape [%lld%s%lld], expected [%lld%s%lld]", shard, name,
                      (long long)t->shape[0], t->ndim == 2 ? ", " : "", t->ndim == 2 ? (long long)t->shape[1] : 0LL,
                      (long long)d0, ndim == 2 ? ", " : "", ndim == 2 ? (long long)d1 : 0LL);
        return NULL;
    }
    return t;
}

static int sf__popcount8(unsigned v) { int c = 0; while (v) { c += v & 1; v >>= 1; } return c; }

SFDEF sf_result sf_flow_shard_load_memory(sf_context *ctx, const void *data, size_t size, const char *name, sf_flow_shard *out)
{
    sf_flow_shard sh;
    const sf_st_tensor *t_occ, *t_oi, *t_int, *t_fi, *t_tr, *t_info, *t_er, *t_eo, *t_es, *t_ed, *t_fm, *t_fo, *t_fv, *t_fr, *t_sm;
    const char *fmt, *cat, *split, *res, *basis;
    const unsigned char *base;
    sf_result r = SF_OK;
    int64_t n, nf, ne, nvals, i;
    size_t nb;
    if (!out) return sf_error(ctx, SF_ERR_INVALID, "flow shard: NULL output");
    memset(out, 0, sizeof *out);
    if (!data) return sf_error(ctx, SF_ERR_INVALID, "flow shard: NULL data");
    if (!name) name = "flow shard";
    memset(&sh, 0, sizeof sh);
    if (((uintptr_t)data & 7) != 0) {           /* tensors of 8-byte elements want 8-byte alignment */
        if (!(sh.owned = (unsigned char *)sf__alloc(ctx, size ? size : 1, 1))) return SF_ERR_NOMEM;
        memcpy(sh.owned, data, size);
        data = sh.owned;
    }
    base = (const unsigned char *)data;
    if ((r = sf_safetensors_parse(ctx, base, size, &sh.st)) != SF_OK) {
        char msg[sizeof ctx->message];
        memcpy(msg, ctx->message, sizeof msg);
        SF_FREE(sh.owned);
        return sf_error(ctx, r, "%s: %s", name, msg);
    }
    fmt = sf_safetensors_meta(&sh.st, "format"); cat = sf_safetensors_meta(&sh.st, "category");
    split = sf_safetensors_meta(&sh.st, "split"); res = sf_safetensors_meta(&sh.st, "res"); basis = sf_safetensors_meta(&sh.st, "basis");
    if (!fmt || strcmp(fmt, SF__FLOW_SHARD_FORMAT) != 0) { r = sf_error(ctx, SF_ERR_FORMAT, "%s: not a flow shard (format '%s', expected '%s')", name, fmt ? fmt : "(none)", SF__FLOW_SHARD_FORMAT); goto fail; }
    sh.category = sf_shape_category_from_name(cat);
    if (sh.category < 0) { r = sf_error(ctx, SF_ERR_FORMAT, "%s: unknown category '%s'", name, cat ? cat : "(none)"); goto fail; }
    for (sh.split = 0; sh.split < 3 && !(split && strcmp(split, sf_flow_split_name(sh.split)) == 0); sh.split++) {}
    if (sh.split == 3) { r = sf_error(ctx, SF_ERR_FORMAT, "%s: unknown split '%s'", name, split ? split : "(none)"); goto fail; }
    sh.res = res ? atoi(res) : 0;
    if (sh.res < 2 || sh.res > 128 || sh.res % 2) { r = sf_error(ctx, SF_ERR_FORMAT, "%s: res '%s' (an even number in [2, 128])", name, res ? res : "(none)"); goto fail; }
    {
        int b = sf_ffd_basis_from_name(basis ? basis : "bspline");
        if (b < 0) { r = sf_error(ctx, SF_ERR_FORMAT, "%s: unknown basis '%s'", name, basis); goto fail; }
        sh.basis = (sf_ffd_basis)b;
    }
    sf_shape_category_cube(sh.category, &sh.cube);
    nb = (size_t)sh.res * sh.res * sh.res / 8;
    t_occ = sf__shard_tensor(ctx, &sh.st, name, "occupancy", SF_DTYPE_U8, 2, -1, (int64_t)nb, &r);
    if (r != SF_OK) goto fail;
    t_fm = sf__shard_tensor(ctx, &sh.st, name, "flow_mask", SF_DTYPE_U8, 2, -1, (int64_t)nb, &r);
    if (r != SF_OK) goto fail;
    nf = t_fm->shape[0];
    t_es = sf__shard_tensor(ctx, &sh.st, name, "eval_src", SF_DTYPE_F32, 2, -1, 3, &r);
    if (r != SF_OK) goto fail;
    ne = t_es->shape[0];
    t_fv = sf__shard_tensor(ctx, &sh.st, name, "flow_values", SF_DTYPE_F16, 2, -1, 3, &r);
    if (r != SF_OK) goto fail;
    nvals = t_fv->shape[0];
    t_int = sf__shard_tensor(ctx, &sh.st, name, "intention", SF_DTYPE_F32, 2, -1, 5, &r);
    if (r != SF_OK) goto fail;
    n = t_int->shape[0];
    t_oi = sf__shard_tensor(ctx, &sh.st, name, "occupancy_index", SF_DTYPE_I32, 1, n, 0, &r);
    t_fi = sf__shard_tensor(ctx, &sh.st, name, "flow_index", SF_DTYPE_I32, 1, n, 0, &r);
    t_tr = sf__shard_tensor(ctx, &sh.st, name, "transform", SF_DTYPE_I32, 2, n, 4, &r);
    t_info = sf__shard_tensor(ctx, &sh.st, name, "info", SF_DTYPE_I32, 2, n, 7, &r);
    t_er = sf__shard_tensor(ctx, &sh.st, name, "eval_residual", SF_DTYPE_F32, 1, n, 0, &r);
    t_eo = sf__shard_tensor(ctx, &sh.st, name, "eval_offset", SF_DTYPE_I64, 1, n + 1, 0, &r);
    t_ed = sf__shard_tensor(ctx, &sh.st, name, "eval_dst", SF_DTYPE_F32, 2, ne, 3, &r);
    t_fo = sf__shard_tensor(ctx, &sh.st, name, "flow_offset", SF_DTYPE_I64, 1, nf + 1, 0, &r);
    t_fr = sf__shard_tensor(ctx, &sh.st, name, "fit_rms", SF_DTYPE_F32, 1, nf, 0, &r);
    t_sm = sf__shard_tensor(ctx, &sh.st, name, "step_mean", SF_DTYPE_F32, 1, nf, 0, &r);
    if (r != SF_OK) goto fail;
    if (n < 1 || nf < 1 || n > 0x7FFFFFFF || nf > 0x7FFFFFFF) { r = sf_error(ctx, SF_ERR_FORMAT, "%s: %lld samples and %lld flows", name, (long long)n, (long long)nf); goto fail; }
    {
        const sf_st_tensor *all[15];
        int k;
        all[14] = t_oi;
        all[0] = t_occ; all[1] = t_int; all[2] = t_fi; all[3] = t_tr; all[4] = t_info; all[5] = t_er; all[6] = t_eo;
        all[7] = t_es; all[8] = t_ed; all[9] = t_fm; all[10] = t_fo; all[11] = t_fv; all[12] = t_fr; all[13] = t_sm;
        for (k = 0; k < 15; k++)
            if (((uintptr_t)all[k]->data % sf_dtype_size(all[k]->dtype)) != 0) {
                r = sf_error(ctx, SF_ERR_FORMAT, "%s: tensor '%s' is not aligned to its %lu-byte elements", name, all[k]->name,
                             (unsigned long)sf_dtype_size(all[k]->dtype));
                goto fail;
            }
    }
    if (!sf__is_little_endian()) { r = sf_error(ctx, SF_ERR_UNSUPPORTED, "%s: flow shards are read on little-endian hosts only", name); goto fail; }
    sh.n = (int)n; sh.n_flows = (int)nf; sh.n_eval = (size_t)ne; sh.n_occupancy = (int)t_occ->shape[0];
    sh.occupancy_index = (const int32_t *)(const void *)t_oi->data;
    sh.occupancy = t_occ->data; sh.flow_mask = t_fm->data;
    sh.intention = (const float *)(const void *)t_int->data; sh.eval_residual = (const float *)(const void *)t_er->data;
    sh.eval_src = (const float *)(const void *)t_es->data; sh.eval_dst = (const float *)(const void *)t_ed->data;
    sh.fit_rms = (const float *)(const void *)t_fr->data; sh.step_mean = (const float *)(const void *)t_sm->data;
    sh.flow_index = (const int32_t *)(const void *)t_fi->data; sh.transform = (const int32_t *)(const void *)t_tr->data;
    sh.info = (const int32_t *)(const void *)t_info->data;
    sh.eval_offset = (const int64_t *)(const void *)t_eo->data; sh.flow_offset = (const int64_t *)(const void *)t_fo->data;
    sh.flow_values = (const uint16_t *)(const void *)t_fv->data;
    /* every index and offset, so that reading a sample can never leave its arrays */
    if (sh.flow_offset[0] != 0 || sh.flow_offset[nf] != nvals) { r = sf_error(ctx, SF_ERR_FORMAT, "%s: flow_offset does not span the %lld value rows", name, (long long)nvals); goto fail; }
    for (i = 0; i < nf; i++) {
        size_t b;
        int64_t cnt = 0;
        if (sh.flow_offset[i + 1] < sh.flow_offset[i]) { r = sf_error(ctx, SF_ERR_FORMAT, "%s: flow_offset decreases at flow %lld", name, (long long)i); goto fail; }
        for (b = 0; b < nb; b++) cnt += sf__popcount8(sh.flow_mask[(size_t)i * nb + b]);
        if (cnt != sh.flow_offset[i + 1] - sh.flow_offset[i]) {
            r = sf_error(ctx, SF_ERR_FORMAT, "%s: flow %lld has %lld mask bits but %lld value rows", name, (long long)i, (long long)cnt,
                         (long long)(sh.flow_offset[i + 1] - sh.flow_offset[i]));
            goto fail;
        }
    }
    if (sh.eval_offset[0] != 0 || sh.eval_offset[n] != ne) { r = sf_error(ctx, SF_ERR_FORMAT, "%s: eval_offset does not span the %lld eval rows", name, (long long)ne); goto fail; }
    for (i = 0; i < n; i++) {
        const int32_t *tr = sh.transform + 4 * i, *inf = sh.info + 7 * i;
        int k;
        if (sh.eval_offset[i + 1] < sh.eval_offset[i]) { r = sf_error(ctx, SF_ERR_FORMAT, "%s: eval_offset decreases at sample %lld", name, (long long)i); goto fail; }
        if (sh.occupancy_index[i] < 0 || sh.occupancy_index[i] >= sh.n_occupancy) { r = sf_error(ctx, SF_ERR_FORMAT, "%s: sample %lld refers to occupancy row %d of %d", name, (long long)i, sh.occupancy_index[i], sh.n_occupancy); goto fail; }
        if (sh.flow_index[i] < 0 || sh.flow_index[i] >= nf) { r = sf_error(ctx, SF_ERR_FORMAT, "%s: sample %lld refers to flow %d of %lld", name, (long long)i, sh.flow_index[i], (long long)nf); goto fail; }
        if (tr[0] < 0 || tr[0] > 3) { r = sf_error(ctx, SF_ERR_FORMAT, "%s: sample %lld turns %d quarter turns (0..3)", name, (long long)i, tr[0]); goto fail; }
        for (k = 1; k < 4; k++)
            if (tr[k] <= -sh.res || tr[k] >= sh.res) { r = sf_error(ctx, SF_ERR_FORMAT, "%s: sample %lld shifts by %d voxels", name, (long long)i, tr[k]); goto fail; }
        if (inf[0] != sh.category || inf[2] < 0 || inf[2] >= SF_FLOW_ATTRIBUTES || inf[3] < 0 || inf[3] >= SF_FLOW_LEVELS ||
            (inf[4] != 1 && inf[4] != -1) || inf[5] < 0 || inf[5] >= SF_FLOW_DATA_TYPE_COUNT || inf[6] < 0 || inf[6] > SF_FLOW_AUG_JITTER) {
            r = sf_error(ctx, SF_ERR_FORMAT, "%s: sample %lld has bad info (%d %d %d %d %d %d %d)", name, (long long)i,
                         inf[0], inf[1], inf[2], inf[3], inf[4], inf[5], inf[6]);
            goto fail;
        }
        for (k = 0; k < 5; k++)
            if (!(sh.intention[5 * i + k] >= 0 && sh.intention[5 * i + k] <= 1)) { r = sf_error(ctx, SF_ERR_FORMAT, "%s: sample %lld has intention %g", name, (long long)i, (double)sh.intention[5 * i + k]); goto fail; }
    }
    *out = sh;
    return SF_OK;
fail:
    sf_safetensors_free(&sh.st);
    SF_FREE(sh.owned);
    return r;
}

#ifndef SF_NO_STDIO
SFDEF sf_result sf_flow_shard_load(sf_context *ctx, const char *path, sf_flow_shard *out)
{
    unsigned char *data = NULL;
    size_t size = 0;
    sf_result r;
    if (out) memset(out, 0, sizeof *out);
    if ((r = sf_read_file(ctx, path, &data, &size)) != SF_OK) return r;
    r = sf_flow_shard_load_memory(ctx, data, size, path, out);
    if (r != SF_OK) { SF_FREE(data); return r; }
    if (out->owned) SF_FREE(data);      /* it was copied (not aligned): keep the copy */
    else out->owned = data;
    return SF_OK;
}
#endif

SFDEF void sf_flow_shard_free(sf_flow_shard *sh)
{
    if (!sh) return;
    sf_safetensors_free(&sh->st);
    SF_FREE(sh->owned);
    SF_FREE(sh->aligned);
    memset(sh, 0, sizeof *sh);
}

SFDEF sf_result sf_flow_shard_sample(sf_context *ctx, const sf_flow_shard *sh, int i, float *voxels, float *intention,
                                     float *flow)
{
    int R;
    size_t nv, nb;
    if (!sh || !sh->occupancy) return sf_error(ctx, SF_ERR_INVALID, "flow shard sample: no shard");
    if (i < 0 || i >= sh->n) return sf_error(ctx, SF_ERR_RANGE, "flow shard sample: %d is not in [0, %d)", i, sh->n);
    R = sh->res; nv = (size_t)R * R * R; nb = nv / 8;
    if (voxels) {
        const int32_t *tr = sh->transform + 4 * (size_t)i;
        const unsigned char *bits = sh->occupancy + nb * (size_t)sh->occupancy_index[i];
        if (tr[0] || tr[1] || tr[2] || tr[3]) {
            float *tmp = sf__scratch(ctx, nv + 16);
            if (!tmp) return SF_ERR_NOMEM;
            sf__unpack_bits_f(bits, nv, tmp);
            sf_grid_move(R, 1, tmp, tr[0], tr + 1, voxels);
        } else sf__unpack_bits_f(bits, nv, voxels);
    }
    if (intention) memcpy(intention, sh->intention + 5 * (size_t)i, 5 * sizeof(float));
    if (flow) {
        const int32_t *tr = sh->transform + 4 * (size_t)i;
        int f = sh->flow_index[i];
        const unsigned char *mask = sh->flow_mask + nb * (size_t)f;
        const uint16_t *vals = sh->flow_values + 3 * (size_t)sh->flow_offset[f];
        float *dense = sf__scratch(ctx, 6 * nv + 16), *moved;
        size_t v, k = 0;
        if (!dense) return SF_ERR_NOMEM;
        moved = dense + 3 * nv;
        for (v = 0; v < nv; v++) {
            if ((mask[v >> 3] >> (v & 7)) & 1) {
                dense[3 * v] = sf__half_to_float(vals[3 * k]); dense[3 * v + 1] = sf__half_to_float(vals[3 * k + 1]);
                dense[3 * v + 2] = sf__half_to_float(vals[3 * k + 2]);
                k++;
            } else dense[3 * v] = dense[3 * v + 1] = dense[3 * v + 2] = 0;
        }
        if (tr[0] || tr[1] || tr[2] || tr[3]) { sf_grid_move(R, 3, dense, tr[0], tr + 1, moved); dense = moved; }
        for (v = 0; v < nv; v++) { flow[v] = dense[3 * v]; flow[nv + v] = dense[3 * v + 1]; flow[2 * nv + v] = dense[3 * v + 2]; }
    }
    return SF_OK;
}

/* --- test-time corruptions ------------------------------------------------------------------- */
static void sf__points_bbox_diag(const float *p, int n, float *diag)
{
    float lo[3] = {FLT_MAX, FLT_MAX, FLT_MAX}, hi[3] = {-FLT_MAX, -FLT_MAX, -FLT_MAX};
    int i, k;
    for (i = 0; i < n; i++) for (k = 0; k < 3; k++) { if (p[3 * i + k] < lo[k]) lo[k] = p[3 * i + k]; if (p[3 * i + k] > hi[k]) hi[k] = p[3 * i + k]; }
    *diag = n ? sqrtf((hi[0] - lo[0]) * (hi[0] - lo[0]) + (hi[1] - lo[1]) * (hi[1] - lo[1]) + (hi[2] - lo[2]) * (hi[2] - lo[2])) : 0;
}

/* empty voxels whose centers lie within r of c: counted, or set when mark */
static size_t sf__ball_voxels(sf_voxel_grid *g, const float c[3], float r, int mark)
{
    int R = g->res, lo[3], hi[3], k, a, b, d;
    float h[3];
    size_t n = 0;
    for (k = 0; k < 3; k++) {
        h[k] = (g->cube.hi[k] - g->cube.lo[k]) / R;
        lo[k] = (int)floorf((c[k] - r - g->cube.lo[k]) / h[k]); hi[k] = (int)floorf((c[k] + r - g->cube.lo[k]) / h[k]);
        if (lo[k] < 0) lo[k] = 0;
        if (hi[k] > R - 1) hi[k] = R - 1;
    }
    for (a = lo[0]; a <= hi[0]; a++) for (b = lo[1]; b <= hi[1]; b++) for (d = lo[2]; d <= hi[2]; d++) {
        float x = g->cube.lo[0] + (a + 0.5f) * h[0] - c[0], y = g->cube.lo[1] + (b + 0.5f) * h[1] - c[1], z = g->cube.lo[2] + (d + 0.5f) * h[2] - c[2];
        unsigned char *o = g->occ + ((size_t)a * R + b) * R + d;
        if (x * x + y * y + z * z <= r * r && !*o) { n++; if (mark) *o = 1; }
    }
    return n;
}

SFDEF sf_result sf_corrupt_noise(sf_context *ctx, sf_voxel_grid *g, const float *points, int n, float percent, sf_rng *rng,
                                 float *achieved_percent)
{
    size_t filled, target, added = 0;
    float d;
    int guard;
    if (!g || !g->occ || !points || n < 1 || !rng) return sf_error(ctx, SF_ERR_INVALID, "corrupt noise: needs a grid and points");
    if (!(percent >= 0 && percent <= 1000)) return sf_error(ctx, SF_ERR_RANGE, "corrupt noise: %g%% (0..1000)", (double)percent);
    filled = sf_voxel_count(g);
    if (!filled) return sf_error(ctx, SF_ERR_INVALID, "corrupt noise: the grid is empty");
    target = (size_t)floor(filled * (double)percent / 100.0 + 0.5);
    sf__points_bbox_diag(points, n, &d);
    for (guard = 0; added < target && guard < 100000; guard++) {
        const float *c = points + 3 * (size_t)sf_rng_below(rng, (uint32_t)n);
        float r = d / 20 + d / 100 * sf_rng_normal(rng);
        size_t more;
        if (r < d / 200) r = d / 200;
        more = sf__ball_voxels(g, c, r, 0);
        if (added + more > target) {           /* bisect this sphere's radius to land on the target */
            float lo = 0, hi = r;
            int it;
            for (it = 0; it < 30; it++) {
                float mid = 0.5f * (lo + hi);
                if (added + sf__ball_voxels(g, c, mid, 0) > target) hi = mid; else lo = mid;
            }
            r = lo;
        }
        added += sf__ball_voxels(g, c, r, 1);
    }
    if (achieved_percent) *achieved_percent = (float)(100.0 * added / filled);
    return SF_OK;
}

SFDEF sf_result sf_corrupt_missing(sf_context *ctx, const sf_mesh *m, const float *points, const int32_t *point_face, int n,
                                   int res, const sf_cube *cube, float percent, sf_rng *rng, sf_voxel_grid *out,
                                   float *achieved_percent)
{
    sf_voxelize_options vo;
    unsigned char *gone = NULL, *trial = NULL;
    float *cent = NULL, *kept = NULL, d;
    int32_t *faces = NULL;
    size_t filled0, target, lost = 0;
    int guard, F, i;
    sf_result r = SF_OK;
    sf_mesh view;
    if (!m || !m->faces || m->n_faces < 1 || !cube || !rng || !out) return sf_error(ctx, SF_ERR_INVALID, "corrupt missing: needs a mesh, a cube and an output");
    if (points && (!point_face || n < 1)) return sf_error(ctx, SF_ERR_INVALID, "corrupt missing: points need their faces");
    if (!(percent >= 0 && percent <= 100)) return sf_error(ctx, SF_ERR_RANGE, "corrupt missing: %g%% (0..100)", (double)percent);
    F = m->n_faces;
    memset(&vo, 0, sizeof vo);
    vo.res = res; vo.use_cube = 1; vo.cube = *cube;
    memset(out, 0, sizeof *out);
    gone = (unsigned char *)sf__calloc(ctx, (size_t)F, 1);
    trial = (unsigned char *)sf__calloc(ctx, (size_t)F, 1);
    cent = (float *)sf__alloc(ctx, 3 * (size_t)F, sizeof(float));
    faces = (int32_t *)sf__alloc(ctx, 3 * (size_t)F, sizeof(int32_t));
    kept = (float *)sf__alloc(ctx, 3 * (size_t)(points ? n : 1), sizeof(float));
    if (!gone || !trial || !cent || !faces || !kept) { r = SF_ERR_NOMEM; goto done; }
    for (i = 0; i < F; i++) {
        int k, c;
        for (k = 0; k < 3; k++) {
            float s = 0;
            for (c = 0; c < 3; c++) s += m->positions[3 * (size_t)m->faces[3 * i + c] + k];
            cent[3 * i + k] = s / 3;
        }
    }
    view = *m; view.normals = NULL; view.colors = NULL; view.faces = faces;
#define SF__MISSING_VOXELIZE(mask, count_out) do {                                                     \
        int nf_ = 0, np_ = 0, j_;                                                                       \
        sf_voxel_grid_free(out);                                                                        \
        if (points) {                                                                                   \
            for (j_ = 0; j_ < n; j_++) if (!(mask)[point_face[j_]]) { memcpy(kept + 3 * (size_t)np_, points + 3 * (size_t)j_, 12); np_++; } \
            if (np_ == 0) { r = sf_voxel_grid_alloc(ctx, out, res, cube); }                           \
            else r = sf_voxelize_points(ctx, kept, np_, &vo, out, NULL);                               \
        } else {                                                                                        \
            for (j_ = 0; j_ < F; j_++) if (!(mask)[j_]) { memcpy(faces + 3 * (size_t)nf_, m->faces + 3 * (size_t)j_, 12); nf_++; } \
            view.n_faces = nf_;                                                                         \
            if (nf_ == 0) r = sf_voxel_grid_alloc(ctx, out, res, cube);                                 \
            else r = sf_voxelize_mesh(ctx, &view, &vo, out);                                            \
        }                                                                                               \
        count_out = r == SF_OK ? sf_voxel_count(out) : 0;                                               \
    } while (0)
    SF__MISSING_VOXELIZE(gone, filled0);
    if (r != SF_OK) goto done;
    if (!filled0) { r = sf_error(ctx, SF_ERR_INVALID, "corrupt missing: the input fills no voxel"); goto done; }
    target = (size_t)floor(filled0 * (double)percent / 100.0 + 0.5);
    if (points) sf__points_bbox_diag(points, n, &d);
    else sf__points_bbox_diag(m->positions, m->n_vertices, &d);
    for (guard = 0; lost < target && guard < 10000; guard++) {
        float c[3], rad = d / 10, lo = 0, hi;
        size_t now;
        int it;
        if (points) memcpy(c, points + 3 * (size_t)sf_rng_below(rng, (uint32_t)n), sizeof c);
        else memcpy(c, cent + 3 * (size_t)sf_rng_below(rng, (uint32_t)F), sizeof c);
        hi = rad;
        for (it = 0; it < 24; it++) {           /* the largest radius <= d/10 that does not pass the target */
            float rr = it == 0 ? rad : 0.5f * (lo + hi), dx, dy, dz;
            for (i = 0; i < F; i++) {
                dx = cent[3 * i] - c[0]; dy = cent[3 * i + 1] - c[1]; dz = cent[3 * i + 2] - c[2];
                trial[i] = gone[i] || dx * dx + dy * dy + dz * dz <= rr * rr;
            }
            SF__MISSING_VOXELIZE(trial, now);
            if (r != SF_OK) goto done;
            if (it == 0 && filled0 - now <= target) { lo = rad; break; }
            if (filled0 - now > target) hi = rr; else lo = rr;
        }
        for (i = 0; i < F; i++) {
            float dx = cent[3 * i] - c[0], dy = cent[3 * i + 1] - c[1], dz = cent[3 * i + 2] - c[2];
            if (dx * dx + dy * dy + dz * dz <= lo * lo) gone[i] = 1;
        }
        SF__MISSING_VOXELIZE(gone, now);
        if (r != SF_OK) goto done;
        lost = filled0 - now;
    }
#undef SF__MISSING_VOXELIZE
    if (achieved_percent) *achieved_percent = (float)(100.0 * lost / filled0);
done:
    SF_FREE(gone); SF_FREE(trial); SF_FREE(cent); SF_FREE(faces); SF_FREE(kept);
    if (r != SF_OK) sf_voxel_grid_free(out);
    return r;
}

#endif /* SF_NO_DATASETS */

/* ============================================================================================== */
/* === flow system: models, deform, kNN ========================================================= */
/* ============================================================================================== */
#if !defined(SF_NO_FLOW) && !defined(SF_NO_DATASETS)

#ifndef SF_NO_TRAINING
#define SF__FLOW_NOW() sf__train_clock_default()
#else
#define SF__FLOW_NOW() 0.0
#endif

#define SF__FLOW_MODEL_FORMAT "shapeflow-flow-model/1"
#define SF__FLOW_CONVENTION "+y up, +x forward, z width; grid (R,R,R) x slowest; flow channels (3,R,R,R) x,y,z"

SFDEF sf_result sf_flow_model_init(sf_context *ctx, sf_flow_model *m, sf_flow_arch arch, int category, sf_ffd_basis basis,
                                   const sf_flownet_options *opts)
{
    sf_result r;
    memset(m, 0, sizeof *m);
    if (!sf_shape_category_name(category)) return sf_error(ctx, SF_ERR_INVALID, "flow model: unknown category %d", category);
    if (basis != SF_FFD_BSPLINE && basis != SF_FFD_BERNSTEIN) return sf_error(ctx, SF_ERR_INVALID, "flow model: unknown basis %d", (int)basis);
    if ((r = sf_flownet_init(ctx, &m->net, arch, opts)) != SF_OK) return r;
    m->category = category;
    m->basis = basis;
    sf_shape_category_cube(category, &m->cube);
    m->flow_unit = (m->cube.hi[0] - m->cube.lo[0]) / (float)m->net.res;   /* one voxel */
    sf_tape_init(&m->tape, ctx);
    m->tape.no_grad = 1;
    return SF_OK;
}

SFDEF void sf_flow_model_free(sf_flow_model *m)
{
    sf_flownet_free(&m->net);
    sf_tape_release(&m->tape);
    memset(m, 0, sizeof *m);
}

static void sf__flow_types_string(int types, char *buf, size_t cap)
{
    int t;
    buf[0] = 0;
    for (t = 0; t < SF_FLOW_DATA_TYPE_COUNT; t++)
        if (types & (1 << t)) {
            size_t n = strlen(buf);
            snprintf(buf + n, cap - n, "%s%s", n ? "," : "", sf_flow_data_type_name(t));
        }
}

static void sf__flow_attributes_string(int category, char *buf, size_t cap)
{
    int a;
    buf[0] = 0;
    for (a = 0; a < SF_FLOW_ATTRIBUTES; a++) {
        size_t n = strlen(buf);
        snprintf(buf + n, cap - n, "%s%s", a ? "," : "", sf_shape_attribute_name(category, a));
    }
}

typedef struct sf__flow_model_save_args { const sf_flow_model *m; const char *const *extra; int n_extra; } sf__flow_model_save_args;

SFDEF sf_result sf_flow_model_save_to_func(sf_context *ctx, const sf_flow_model *m, const char *const *extra, int n_extra,
                                           sf_write_fn fn, void *user)
{
    char res[16], lo[96], hi[96], b[3][32], types[64], attrs[256], steps[32];
    const char **kv;
    float voxel = (m->cube.hi[0] - m->cube.lo[0]) / (float)m->net.res;
    sf_params view;
    int k, n = 0;
    sf_result r;
    if (n_extra < 0 || (n_extra && !extra)) return sf_error(ctx, SF_ERR_INVALID, "flow model save: bad extra metadata");
    if (m->flow_unit != 1.0f && m->flow_unit != voxel)
        return sf_error(ctx, SF_ERR_INVALID, "flow model save: flow_unit %g is neither one voxel (%g) nor 1", (double)m->flow_unit, (double)voxel);
    kv = (const char **)sf__alloc(ctx, 2 * ((size_t)n_extra + 16), sizeof(char *));
    if (!kv) return SF_ERR_NOMEM;
    snprintf(res, sizeof res, "%d", m->net.res);
    for (k = 0; k < 3; k++) sf__format_float(b[k], sizeof b[k], m->cube.lo[k]);
    snprintf(lo, sizeof lo, "%s,%s,%s", b[0], b[1], b[2]);
    for (k = 0; k < 3; k++) sf__format_float(b[k], sizeof b[k], m->cube.hi[k]);
    snprintf(hi, sizeof hi, "%s,%s,%s", b[0], b[1], b[2]);
    sf__flow_types_string(m->types, types, sizeof types);
    sf__flow_attributes_string(m->category, attrs, sizeof attrs);
    snprintf(steps, sizeof steps, "%lld", m->steps);
#define SF__KV(key, value) do { kv[2 * n] = (key); kv[2 * n + 1] = (value); n++; } while (0)
    SF__KV("format", SF__FLOW_MODEL_FORMAT);
    SF__KV("arch", sf_flow_arch_name(m->net.arch));
    SF__KV("res", res);
    SF__KV("category", sf_shape_category_name(m->category));
    SF__KV("attributes", attrs);
    SF__KV("basis", sf_ffd_basis_name(m->basis));
    SF__KV("lo", lo);
    SF__KV("hi", hi);
    SF__KV("convention", SF__FLOW_CONVENTION);
    SF__KV("types", types);
    SF__KV("steps", steps);
    SF__KV("flow_unit", m->flow_unit == 1.0f ? "cube" : "voxel");
    SF__KV("dataset", m->dataset);
#undef SF__KV
    for (k = 0; k < n_extra; k++) { kv[2 * n] = extra[2 * k]; kv[2 * n + 1] = extra[2 * k + 1]; n++; }
    if ((r = sf_flownet_state(ctx, &m->net, &view)) == SF_OK) {
        r = sf_checkpoint_save_to_func(ctx, fn, user, &view, NULL, kv, n);
        sf_flownet_state_release(&view);
    }
    SF_FREE((void *)kv);
    return r;
}

SFDEF const char *sf_flow_model_meta(const sf_safetensors *st, const char *key) { return sf_safetensors_meta(st, key); }

/* Every tensor the architecture needs is in st, float, with its shape: checked before anything is
   allocated, so a corrupt model file costs no 40M-parameter network. */
static sf_result sf__flownet_check_file(sf_context *ctx, const sf_safetensors *st, sf_flow_arch arch, const char *name)
{
    sf_flownet layout;
    int i, k, j;
    if (sf_flownet_layout(ctx, &layout, arch) != SF_OK) return ctx->result;
    for (i = 0; i < layout.n_layers; i++) {
        sf__flow_pspec spec[6];
        int n = sf__flow_layer_specs(&layout.layers[i], spec);
        for (k = 0; k < n; k++) {
            char tn[48];
            const sf_st_tensor *t;
            snprintf(tn, sizeof tn, "%s%s", layout.layers[i].name, spec[k].suffix);
            t = sf_safetensors_find(st, tn);
            if (!t) return sf_error(ctx, SF_ERR_FORMAT, "%s: no tensor \"%s\" (a %s needs it)", name, tn, sf_flow_arch_name(arch));
            if (t->dtype != SF_DTYPE_F32 && t->dtype != SF_DTYPE_F16 && t->dtype != SF_DTYPE_BF16 && t->dtype != SF_DTYPE_F64)
                return sf_error(ctx, SF_ERR_FORMAT, "%s: \"%s\" is not a float tensor", name, tn);
            if (t->ndim != spec[k].ndim)
                return sf_error(ctx, SF_ERR_SHAPE, "%s: \"%s\" has %d dimensions, a %s's has %d", name, tn, t->ndim, sf_flow_arch_name(arch), spec[k].ndim);
            for (j = 0; j < t->ndim; j++)
                if (t->shape[j] != spec[k].shape[j]) return sf_error(ctx, SF_ERR_SHAPE, "%s: \"%s\" has the wrong shape for a %s", name, tn, sf_flow_arch_name(arch));
        }
    }
    return SF_OK;
}


SFDEF sf_result sf_flow_model_load_memory(sf_context *ctx, const void *data, size_t size, const char *name, int for_training,
                                          sf_flow_model *out)
{
    sf_safetensors st;
    const char *fmt, *arch_s, *res_s, *cat_s, *attr_s, *basis_s, *lo_s, *hi_s, *types_s, *steps_s, *ds, *unit_s;
    char want[256], *end;
    int arch, category, basis, types = 0;
    long long steps = 0;
    sf_flownet_options no;
    sf_params view;
    sf_cube cube;
    sf_result r;
    memset(out, 0, sizeof *out);
    if (!name) name = "model";
    if ((r = sf_safetensors_parse(ctx, data, size, &st)) != SF_OK) {
        char msg[sizeof ctx->message];
        memcpy(msg, ctx->message, sizeof msg);
        return sf_error(ctx, r, "%s: %s", name, msg);
    }
    fmt = sf_safetensors_meta(&st, "format");
    arch_s = sf_safetensors_meta(&st, "arch");
    res_s = sf_safetensors_meta(&st, "res");
    cat_s = sf_safetensors_meta(&st, "category");
    attr_s = sf_safetensors_meta(&st, "attributes");
    basis_s = sf_safetensors_meta(&st, "basis");
    lo_s = sf_safetensors_meta(&st, "lo");
    hi_s = sf_safetensors_meta(&st, "hi");
    types_s = sf_safetensors_meta(&st, "types");
    steps_s = sf_safetensors_meta(&st, "steps");
    ds = sf_safetensors_meta(&st, "dataset");
    unit_s = sf_safetensors_meta(&st, "flow_unit");
    arch = arch_s ? sf_flow_arch_from_name(arch_s) : -1;
    category = cat_s ? sf_shape_category_from_name(cat_s) : -1;
    basis = basis_s ? sf_ffd_basis_from_name(basis_s) : -1;
    if (!fmt || strcmp(fmt, SF__FLOW_MODEL_FORMAT) != 0)
        r = sf_error(ctx, SF_ERR_FORMAT, "%s: not a flow model (metadata \"format\" is %.40s, not " SF__FLOW_MODEL_FORMAT ")", name,
                     fmt ? fmt : "missing");
    else if (arch < 0)
        r = sf_error(ctx, SF_ERR_FORMAT, "%s: unknown architecture \"%.40s\"", name, arch_s ? arch_s : "(missing)");
    else if (category < 0)
        r = sf_error(ctx, SF_ERR_FORMAT, "%s: unknown category \"%.40s\"", name, cat_s ? cat_s : "(missing)");
    else if (basis < 0)
        r = sf_error(ctx, SF_ERR_FORMAT, "%s: unknown basis \"%.40s\"", name, basis_s ? basis_s : "(missing)");
    else if (!lo_s || !hi_s || !sf__parse_vec3(lo_s, cube.lo) || !sf__parse_vec3(hi_s, cube.hi) ||
             !(cube.hi[0] > cube.lo[0] && cube.hi[1] > cube.lo[1] && cube.hi[2] > cube.lo[2]))
        r = sf_error(ctx, SF_ERR_FORMAT, "%s: metadata \"lo\" and \"hi\" must be \"x,y,z\" with lo < hi", name);
    else if (steps_s && (steps = strtoll(steps_s, &end, 10), *end || steps < 0))
        r = sf_error(ctx, SF_ERR_FORMAT, "%s: bad \"steps\" \"%.40s\"", name, steps_s);
    else if (unit_s && strcmp(unit_s, "voxel") != 0 && strcmp(unit_s, "cube") != 0)
        r = sf_error(ctx, SF_ERR_FORMAT, "%s: \"flow_unit\" \"%.40s\" (voxel or cube)", name, unit_s);
    if (r == SF_OK) {
        sf__flow_attributes_string(category, want, sizeof want);
        if (!attr_s || strcmp(attr_s, want) != 0)
            r = sf_error(ctx, SF_ERR_FORMAT, "%s: attributes \"%.120s\" are not this library's %s attributes (%s)", name,
                         attr_s ? attr_s : "(missing)", cat_s, want);
    }
    if (r == SF_OK && types_s && *types_s) {
        const char *p = types_s;
        while (*p && r == SF_OK) {
            int t, len = 0, hit = -1;
            while (p[len] && p[len] != ',') len++;
            for (t = 0; t < SF_FLOW_DATA_TYPE_COUNT; t++)
                if ((int)strlen(sf_flow_data_type_name(t)) == len && strncmp(p, sf_flow_data_type_name(t), (size_t)len) == 0) hit = t;
            if (hit < 0) r = sf_error(ctx, SF_ERR_FORMAT, "%s: unknown input type in \"types\" \"%.40s\"", name, types_s);
            else types |= 1 << hit;
            p += len;
            if (*p == ',') p++;
        }
    }
    if (r == SF_OK) r = sf__flownet_check_file(ctx, &st, (sf_flow_arch)arch, name);
    if (r == SF_OK) {
        memset(&no, 0, sizeof no);
        no.inference = !for_training;
        r = sf_flow_model_init(ctx, out, (sf_flow_arch)arch, category, (sf_ffd_basis)basis, &no);
    }
    if (r == SF_OK && res_s && atoi(res_s) != out->net.res)
        r = sf_error(ctx, SF_ERR_FORMAT, "%s: \"res\" %.20s does not match %s (%d)", name, res_s, arch_s, out->net.res);
    if (r == SF_OK) {
        out->cube = cube;
        out->types = types;
        out->steps = steps;
        out->flow_unit = unit_s && strcmp(unit_s, "voxel") == 0 ? (cube.hi[0] - cube.lo[0]) / (float)out->net.res : 1.0f;
        if (ds) snprintf(out->dataset, sizeof out->dataset, "%s", ds);
        if ((r = sf_flownet_state(ctx, &out->net, &view)) == SF_OK) {
            r = sf_checkpoint_load_memory(ctx, data, size, &view, NULL);
            sf_flownet_state_release(&view);
            if (r != SF_OK) {
                char msg[sizeof ctx->message];
                memcpy(msg, ctx->message, sizeof msg);
                r = sf_error(ctx, r, "%s: %s", name, msg);
            }
        }
        if (r != SF_OK) sf_flow_model_free(out);
    }
    sf_safetensors_free(&st);
    return r;
}

#ifndef SF_NO_STDIO
static sf_result sf__produce_flow_model(sf_context *ctx, sf_write_fn fn, void *fn_user, void *user)
{
    const sf__flow_model_save_args *a = (const sf__flow_model_save_args *)user;
    return sf_flow_model_save_to_func(ctx, a->m, a->extra, a->n_extra, fn, fn_user);
}
SFDEF sf_result sf_flow_model_save(sf_context *ctx, const char *path, const sf_flow_model *m, const char *const *extra, int n_extra)
{
    sf__flow_model_save_args a;
    a.m = m; a.extra = extra; a.n_extra = n_extra;
    return sf_write_file_atomic(ctx, path, sf__produce_flow_model, &a);
}
SFDEF sf_result sf_flow_model_load(sf_context *ctx, const char *path, int for_training, sf_flow_model *out)
{
    unsigned char *data;
    size_t size;
    sf_result r;
    memset(out, 0, sizeof *out);
    if ((r = sf_read_file(ctx, path, &data, &size)) != SF_OK) return r;
    r = sf_flow_model_load_memory(ctx, data, size, path, for_training, out);
    SF_FREE(data);
    return r;
}
#endif

SFDEF sf_result sf_flow_model_predict(sf_context *ctx, sf_flow_model *m, const float *voxels, const float *intentions, int n,
                                      float *out)
{
    int R = m->net.res, sv[5], si[2];
    sf_tensor *vox, *intent;
    sf_flownet_output o;
    sf_result r;
    if (n < 1) return sf_error(ctx, SF_ERR_INVALID, "flow predict: n = %d", n);
    m->tape.ctx = ctx;
    m->tape.no_grad = 1;
    sf_tape_reset(&m->tape);
    sv[0] = n; sv[1] = 1; sv[2] = sv[3] = sv[4] = R;
    si[0] = n; si[1] = m->net.n_intentions;
    vox = sf_tape_from(&m->tape, 5, sv, voxels);
    intent = sf_tape_from(&m->tape, 2, si, intentions);
    if (!vox || !intent) return ctx->result != SF_OK ? ctx->result : SF_ERR_NOMEM;
    if ((r = sf_flownet_forward(&m->tape, &m->net, vox, intent, 0, &o)) != SF_OK) return r;
    if (m->net.out_channels == 3 && m->flow_unit != 1.0f) {
        size_t i;
        for (i = 0; i < o.out->size; i++) out[i] = o.out->data[i] * m->flow_unit;
    } else memcpy(out, o.out->data, sizeof(float) * o.out->size);
    return SF_OK;
}

SFDEF sf_result sf_flow_model_prepare(sf_context *ctx, sf_flow_model *m, int n)
{
    size_t nv = (size_t)m->net.res * m->net.res * m->net.res;
    float *vox, *intent, *out;
    sf_result r = SF_OK;
    int k, i;
    if (n < 1) return sf_error(ctx, SF_ERR_INVALID, "flow prepare: n = %d", n);
    vox = (float *)sf__calloc(ctx, nv * (size_t)n, sizeof(float));
    intent = (float *)sf__alloc(ctx, SF_FLOW_ATTRIBUTES * (size_t)n, sizeof(float));
    out = (float *)sf__alloc(ctx, (size_t)m->net.out_channels * nv * (size_t)n, sizeof(float));
    if (!vox || !intent || !out) r = SF_ERR_NOMEM;
    for (i = 0; r == SF_OK && i < SF_FLOW_ATTRIBUTES * n; i++) intent[i] = 0.5f;
    for (k = 0; k < 2 && r == SF_OK; k++) r = sf_flow_model_predict(ctx, m, vox, intent, n, out);
    SF_FREE(vox); SF_FREE(intent); SF_FREE(out);
    return r;
}

SFDEF sf_result sf_flow_intention_parse(sf_context *ctx, int category, const char *spec, float intention[SF_FLOW_ATTRIBUTES])
{
    const char *p = spec;
    char list[256];
    int a;
    if (!sf_shape_category_name(category)) return sf_error(ctx, SF_ERR_INVALID, "intention: unknown category %d", category);
    for (a = 0; a < SF_FLOW_ATTRIBUTES; a++) intention[a] = 0.5f;
    sf__flow_attributes_string(category, list, sizeof list);
    if (!spec || !*spec) return sf_error(ctx, SF_ERR_INVALID, "intention: empty; name one of the %s attributes: %s", sf_shape_category_name(category), list);
    while (*p) {
        char name[32];
        int len = 0, sign = 1, hit;
        while (p[len] && p[len] != ',') len++;
        if (len > 0 && (p[len - 1] == '+' || p[len - 1] == '-')) { sign = p[len - 1] == '+' ? 1 : -1; len--; }
        if (len <= 0 || len >= (int)sizeof name)
            return sf_error(ctx, SF_ERR_INVALID, "intention: bad item in \"%.60s\"; the %s attributes: %s", spec, sf_shape_category_name(category), list);
        memcpy(name, p, (size_t)len);
        name[len] = 0;
        hit = sf_shape_attribute_from_name(category, name);
        if (hit < 0)
            return sf_error(ctx, SF_ERR_INVALID, "intention: \"%s\" is not a %s attribute; the %s attributes: %s", name,
                            sf_shape_category_name(category), sf_shape_category_name(category), list);
        intention[hit] = sign > 0 ? 1.0f : 0.0f;
        p += len + (p[len] == '+' || p[len] == '-');
        if (*p == ',') p++;
    }
    return SF_OK;
}

SFDEF sf_result sf_flow_input_voxels(sf_context *ctx, const sf_mesh *input, int as_points, int res, const sf_cube *cube,
                                     float *voxels, int *n_outside)
{
    sf_voxelize_options vo;
    sf_voxel_grid g;
    sf_result r;
    int outside = 0, i, k;
    memset(&vo, 0, sizeof vo);
    memset(&g, 0, sizeof g);
    vo.res = res; vo.use_cube = 1; vo.cube = *cube;
    for (i = 0; i < input->n_vertices; i++)
        for (k = 0; k < 3; k++) {
            float x = input->positions[3 * (size_t)i + k];
            if (!(x >= cube->lo[k] && x <= cube->hi[k])) { outside++; break; }
        }
    if (n_outside) *n_outside = outside;
    if (input->n_vertices == 0) { memset(voxels, 0, sizeof(float) * (size_t)res * res * res); return SF_OK; }
    if (as_points || input->n_faces == 0) r = sf_voxelize_points(ctx, input->positions, input->n_vertices, &vo, &g, NULL);
    else {
        sf_mesh view = *input;
        view.normals = NULL; view.colors = NULL;
        r = sf_voxelize_mesh(ctx, &view, &vo, &g);
    }
    if (r != SF_OK) return r;
    sf_voxel_grid_to_floats(&g, voxels);
    sf_voxel_grid_free(&g);
    return SF_OK;
}

SFDEF sf_result sf_flow_deform(sf_context *ctx, sf_flow_model *m, sf_mesh *input, const sf_flow_deform_options *opts,
                               sf_flow_deform_report *report)
{
    sf_flow_deform_options o;
    sf_flow_deform_report rep;
    sf_flow_field f;
    float intention[SF_FLOW_ATTRIBUTES], *vox = NULL, *chw = NULL, *before = NULL;
    int R = m->net.res, step, a, zero = 1;
    size_t nv = (size_t)R * R * R, i, np = 3 * (size_t)input->n_vertices;
    sf_result r = SF_OK;
    memset(&o, 0, sizeof o);
    if (opts) o = *opts;
    memset(&rep, 0, sizeof rep);
    memset(&f, 0, sizeof f);
    if (o.steps == 0) o.steps = 1;
    if (o.steps < 0 || o.steps > SF_FLOW_MAX_STEPS) return sf_error(ctx, SF_ERR_INVALID, "deform: steps %d (1 to %d)", o.steps, SF_FLOW_MAX_STEPS);
    if (m->net.out_channels != 3)
        return sf_error(ctx, SF_ERR_INVALID, "deform: %s is a synthesis network (it predicts occupancy, not a flow)", sf_flow_arch_name(m->net.arch));
    for (a = 0; a < SF_FLOW_ATTRIBUTES; a++) {
        if (!(o.intention[a] >= 0.0f && o.intention[a] <= 1.0f)) return sf_error(ctx, SF_ERR_INVALID, "deform: intention %d is %g (0 to 1)", a, (double)o.intention[a]);
        if (o.intention[a] != 0.0f) zero = 0;
    }
    for (a = 0; a < SF_FLOW_ATTRIBUTES; a++) intention[a] = zero ? 0.5f : o.intention[a];
    if (input->n_vertices < 1) return sf_error(ctx, SF_ERR_INVALID, "deform: the input has no points");
    for (i = 0; i < np; i++) if (!isfinite(input->positions[i])) return sf_error(ctx, SF_ERR_INVALID, "deform: the input has a coordinate that is not finite");
    vox = (float *)sf__alloc(ctx, nv, sizeof(float));
    chw = (float *)sf__alloc(ctx, 3 * nv, sizeof(float));
    before = (float *)sf__alloc(ctx, np, sizeof(float));
    if (!vox || !chw || !before) { r = SF_ERR_NOMEM; goto done; }
    if ((r = sf_flow_field_alloc(ctx, &f, R, &m->cube, m->basis)) != SF_OK) goto done;
    memcpy(before, input->positions, sizeof(float) * np);
    for (step = 0; step < o.steps; step++) {
        double t0 = SF__FLOW_NOW(), t1, t2;
        size_t occ = 0;
        int outside = 0;
        if ((r = sf_flow_input_voxels(ctx, input, o.as_points, R, &m->cube, vox, &outside)) != SF_OK) goto done;
        for (i = 0; i < nv; i++) occ += vox[i] != 0.0f;
        if (occ == 0) rep.warnings |= SF_FLOW_WARN_EMPTY;
        if (occ * 2 > nv) rep.warnings |= SF_FLOW_WARN_FULL;
        if (outside) rep.warnings |= SF_FLOW_WARN_OUTSIDE;
        if (step == 0) { rep.occupancy = (float)occ / (float)nv; rep.n_outside = outside; }
        t1 = SF__FLOW_NOW();
        if ((r = sf_flow_model_predict(ctx, m, vox, intention, 1, chw)) != SF_OK) goto done;
        for (i = 0; i < 3 * nv; i++)
            if (!isfinite(chw[i])) { r = sf_error(ctx, SF_ERR_RANGE, "deform: the network's flow is not finite at step %d (a corrupt model?)", step + 1); goto done; }
        sf_flow_field_from_channels(&f, chw);
        t2 = SF__FLOW_NOW();
        if (input->n_faces > 0 && input->normals) r = sf_ffd_apply_mesh(ctx, &f, input);
        else r = sf_ffd_apply(ctx, &f, input->positions, input->n_vertices, input->positions);
        if (r != SF_OK) goto done;
        if (o.flows) {
            sf_flow_field *dst = &o.flows[step];
            if (!dst->v && (r = sf_flow_field_alloc(ctx, dst, R, &m->cube, m->basis)) != SF_OK) goto done;
            if (dst->res != R) { r = sf_error(ctx, SF_ERR_SHAPE, "deform: flows[%d] has res %d, the model %d", step, dst->res, R); goto done; }
            dst->cube = m->cube; dst->basis = m->basis;
            memcpy(dst->v, f.v, sizeof(float) * 3 * nv);
        }
        rep.seconds_voxelize += t1 - t0;
        rep.seconds_network += t2 - t1;
        rep.seconds_ffd += SF__FLOW_NOW() - t2;
    }
    for (i = 0; i < np; i += 3) {
        double dx = input->positions[i] - before[i], dy = input->positions[i + 1] - before[i + 1], dz = input->positions[i + 2] - before[i + 2];
        double d = sqrt(dx * dx + dy * dy + dz * dz);
        if (d > rep.max_displacement) rep.max_displacement = d;
    }
done:
    if (report) *report = rep;
    sf_flow_field_free(&f);
    SF_FREE(vox); SF_FREE(chw); SF_FREE(before);
    return r;
}

/* --- kNN ----------------------------------------------------------------------------------------- */
/* Orders pts[lo, hi) as an implicit k-d tree: the median (by the widest axis) at mid = (lo + hi) / 2,
   the smaller half before it, recursively. Quickselect by nth-element partitioning. */
static void sf__kd_build(float *pts, unsigned char *axis, int lo, int hi)
{
    while (hi - lo > 1) {
        int mid = (lo + hi) / 2, ax = 0, k, i, a = lo, b = hi - 1;
        float mn[3] = {FLT_MAX, FLT_MAX, FLT_MAX}, mx[3] = {-FLT_MAX, -FLT_MAX, -FLT_MAX};
        for (i = lo; i < hi; i++)
            for (k = 0; k < 3; k++) { float v = pts[3 * i + k]; if (v < mn[k]) mn[k] = v; if (v > mx[k]) mx[k] = v; }
        for (k = 1; k < 3; k++) if (mx[k] - mn[k] > mx[ax] - mn[ax]) ax = k;
        axis[mid] = (unsigned char)ax;
        while (b > a) {            /* Hoare-style selection of the mid-th smallest along ax */
            float pivot = pts[3 * ((a + b) / 2) + ax];
            int l = a, r = b;
            while (l <= r) {
                while (pts[3 * l + ax] < pivot) l++;
                while (pts[3 * r + ax] > pivot) r--;
                if (l <= r) {
                    for (k = 0; k < 3; k++) { float t = pts[3 * l + k]; pts[3 * l + k] = pts[3 * r + k]; pts[3 * r + k] = t; }
                    l++; r--;
                }
            }
            if (mid <= r) b = r;
            else if (mid >= l) a = l;
            else break;
        }
        sf__kd_build(pts, axis, lo, mid);
        lo = mid + 1;              /* the upper half by the loop */
    }
    if (hi - lo == 1) axis[lo] = 0;
}

static void sf__kd_nearest(const float *pts, const unsigned char *axis, int lo, int hi, const float q[3], float *best2)
{
    while (hi > lo) {
        int mid = (lo + hi) / 2, ax = axis[mid];
        const float *p = pts + 3 * (size_t)mid;
        float dx = p[0] - q[0], dy = p[1] - q[1], dz = p[2] - q[2], d2 = dx * dx + dy * dy + dz * dz, diff = q[ax] - p[ax];
        if (d2 < *best2) *best2 = d2;
        if (diff < 0) {            /* near side first, the far side only if the plane is nearer than the best */
            if (diff * diff < *best2) sf__kd_nearest(pts, axis, mid + 1, hi, q, best2);
            hi = mid;
        } else {
            if (diff * diff < *best2) sf__kd_nearest(pts, axis, lo, mid, q, best2);
            lo = mid + 1;
        }
    }
}

SFDEF sf_result sf_flow_knn_add(sf_context *ctx, sf_flow_knn *db, const float *points, int n,
                                const float intention[SF_FLOW_ATTRIBUTES], int64_t id)
{
    int64_t o;
    int i, k;
    double c[3] = {0, 0, 0};
    if (n < 1) return sf_error(ctx, SF_ERR_INVALID, "knn add: an entry needs points (n = %d)", n);
    for (i = 0; i < 3 * n; i++) if (!isfinite(points[i])) return sf_error(ctx, SF_ERR_INVALID, "knn add: a point is not finite");
    if (db->n_entries == db->cap_entries) {
        int cap = db->cap_entries ? db->cap_entries * 2 : 256;
        int64_t *off = (int64_t *)SF_REALLOC(db->offset, sizeof(int64_t) * ((size_t)cap + 1));
        float *cen, *inten;
        int64_t *ids;
        if (!off) return sf_error(ctx, SF_ERR_NOMEM, "knn add: out of memory");
        db->offset = off;
        if (db->n_entries == 0) db->offset[0] = 0;
        cen = (float *)SF_REALLOC(db->centroid, sizeof(float) * 3 * (size_t)cap);
        if (!cen) return sf_error(ctx, SF_ERR_NOMEM, "knn add: out of memory");
        db->centroid = cen;
        cen = (float *)SF_REALLOC(db->box, sizeof(float) * 6 * (size_t)cap);
        if (!cen) return sf_error(ctx, SF_ERR_NOMEM, "knn add: out of memory");
        db->box = cen;
        inten = (float *)SF_REALLOC(db->intention, sizeof(float) * SF_FLOW_ATTRIBUTES * (size_t)cap);
        if (!inten) return sf_error(ctx, SF_ERR_NOMEM, "knn add: out of memory");
        db->intention = inten;
        ids = (int64_t *)SF_REALLOC(db->id, sizeof(int64_t) * (size_t)cap);
        if (!ids) return sf_error(ctx, SF_ERR_NOMEM, "knn add: out of memory");
        db->id = ids;
        db->cap_entries = cap;
    }
    if (db->n_points + n > db->cap_points) {
        int64_t cap = db->cap_points ? db->cap_points : 65536;
        float *p;
        unsigned char *ax;
        while (cap < db->n_points + n) cap *= 2;
        p = (float *)SF_REALLOC(db->points, sizeof(float) * 3 * (size_t)cap);
        if (!p) return sf_error(ctx, SF_ERR_NOMEM, "knn add: out of memory");
        db->points = p;
        ax = (unsigned char *)SF_REALLOC(db->axis, (size_t)cap);
        if (!ax) return sf_error(ctx, SF_ERR_NOMEM, "knn add: out of memory");
        db->axis = ax;
        db->cap_points = cap;
    }
    o = db->n_points;
    memcpy(db->points + 3 * o, points, sizeof(float) * 3 * (size_t)n);
    sf__kd_build(db->points + 3 * o, db->axis + o, 0, n);
    for (i = 0; i < n; i++) for (k = 0; k < 3; k++) c[k] += points[3 * i + k];
    for (k = 0; k < 3; k++) db->centroid[3 * (size_t)db->n_entries + k] = (float)(c[k] / n);
    {
        float *bx = db->box + 6 * (size_t)db->n_entries;
        for (k = 0; k < 3; k++) { bx[k] = points[k]; bx[3 + k] = points[k]; }
        for (i = 1; i < n; i++)
            for (k = 0; k < 3; k++) {
                float v = points[3 * i + k];
                if (v < bx[k]) bx[k] = v;
                if (v > bx[3 + k]) bx[3 + k] = v;
            }
    }
    memcpy(db->intention + SF_FLOW_ATTRIBUTES * (size_t)db->n_entries, intention, sizeof(float) * SF_FLOW_ATTRIBUTES);
    db->id[db->n_entries] = id;
    db->n_points += n;
    db->n_entries++;
    db->offset[db->n_entries] = db->n_points;
    return SF_OK;
}

typedef struct sf__knn_cand { float key; int entry; } sf__knn_cand;
static int sf__knn_cand_cmp(const void *a, const void *b)
{
    const sf__knn_cand *x = (const sf__knn_cand *)a, *y = (const sf__knn_cand *)b;
    if (x->key != y->key) return x->key < y->key ? -1 : 1;
    return x->entry - y->entry;
}

SFDEF sf_result sf_flow_knn_query(sf_context *ctx, const sf_flow_knn *db, const float *points, int n,
                                  const float intention[SF_FLOW_ATTRIBUTES], int k, sf_flow_knn_result *out)
{
    sf__knn_cand *cand;
    double c[3] = {0, 0, 0}, best[64], wsum = 0;
    int best_e[64], nc = 0, i, j, nb = 0;
    memset(out, 0, sizeof *out);
    if (k < 1 || k > 64) return sf_error(ctx, SF_ERR_INVALID, "knn query: k = %d (1 to 64)", k);
    if (n < 1) return sf_error(ctx, SF_ERR_INVALID, "knn query: no points");
    if (db->n_entries == 0) return SF_OK;
    cand = (sf__knn_cand *)sf__alloc(ctx, (size_t)db->n_entries, sizeof(sf__knn_cand));
    if (!cand) return SF_ERR_NOMEM;
    {
        int maxq = db->max_query_points == 0 ? 256 : db->max_query_points;
        if (maxq > 0 && n > maxq) {   /* evenly spread points of the query, into the scratch copy */
            float *sub = (float *)sf__alloc(ctx, 3 * (size_t)maxq, sizeof(float));
            sf_result r;
            sf_flow_knn view = *db;
            if (!sub) { SF_FREE(cand); return SF_ERR_NOMEM; }
            for (i = 0; i < maxq; i++) memcpy(sub + 3 * (size_t)i, points + 3 * ((size_t)i * n / maxq), 3 * sizeof(float));
            view.max_query_points = -1;
            SF_FREE(cand);
            r = sf_flow_knn_query(ctx, &view, sub, maxq, intention, k, out);
            SF_FREE(sub);
            return r;
        }
    }
    for (i = 0; i < n; i++) for (j = 0; j < 3; j++) c[j] += points[3 * i + j];
    for (j = 0; j < 3; j++) c[j] /= n;
    for (i = 0; i < db->n_entries; i++) {
        const float *e = db->centroid + 3 * (size_t)i;
        double dx = e[0] - c[0], dy = e[1] - c[1], dz = e[2] - c[2];
        if (memcmp(db->intention + SF_FLOW_ATTRIBUTES * (size_t)i, intention, sizeof(float) * SF_FLOW_ATTRIBUTES) != 0) continue;
        cand[nc].key = (float)(dx * dx + dy * dy + dz * dz);
        cand[nc].entry = i;
        nc++;
    }
    qsort(cand, (size_t)nc, sizeof *cand, sf__knn_cand_cmp);
    out->visited = nc;
    for (i = 0; i < nc; i++) {
        int e = cand[i].entry, cut = 0;
        int64_t o = db->offset[e];
        int ne = (int)(db->offset[e + 1] - o);
        const float *ep = db->points + 3 * o;
        const unsigned char *ea = db->axis + o;
        /* the k-th best so far bounds the sum: beyond it this entry cannot enter the list */
        double bound = nb == k ? best[k - 1] * n : DBL_MAX, sum = 0;
        if (nb == k) {
            /* a lower bound first: a point's nearest entry point is no nearer than the entry's box */
            const float *bx = db->box + 6 * (size_t)e;
            double lb = 0;
            for (j = 0; j < n && lb <= bound; j++) {
                const float *q = points + 3 * (size_t)j;
                double d2 = 0;
                int a;
                for (a = 0; a < 3; a++) {
                    double t = q[a] < bx[a] ? (double)bx[a] - q[a] : q[a] > bx[3 + a] ? (double)q[a] - bx[3 + a] : 0;
                    d2 += t * t;
                }
                lb += sqrt(d2);
            }
            if (lb > bound) { out->abandoned++; continue; }
        }
        for (j = 0; j < n; j++) {
            float b2 = FLT_MAX;
            sf__kd_nearest(ep, ea, 0, ne, points + 3 * (size_t)j, &b2);
            sum += sqrt((double)b2);
            if (sum > bound) { cut = 1; break; }
        }
        if (cut) { out->abandoned++; continue; }
        {
            double d = sum / n;
            int pos = nb < k ? nb : k - 1;
            if (nb == k && !(d < best[k - 1])) continue;
            while (pos > 0 && (best[pos - 1] > d || (best[pos - 1] == d && best_e[pos - 1] > e))) { best[pos] = best[pos - 1]; best_e[pos] = best_e[pos - 1]; pos--; }
            best[pos] = d; best_e[pos] = e;
            if (nb < k) nb++;
        }
    }
    SF_FREE(cand);
    out->n = nb;
    for (i = 0; i < nb; i++) { out->id[i] = db->id[best_e[i]]; out->distance[i] = (float)best[i]; }
    if (nb > 0 && best[0] == 0.0) {               /* an exact match: its flow alone */
        out->weight[0] = 1.0f;
        return SF_OK;
    }
    for (i = 0; i < nb; i++) wsum += 1.0 / best[i];
    for (i = 0; i < nb; i++) out->weight[i] = (float)(1.0 / best[i] / wsum);
    return SF_OK;
}

SFDEF void sf_flow_knn_free(sf_flow_knn *db)
{
    SF_FREE(db->offset); SF_FREE(db->points); SF_FREE(db->axis); SF_FREE(db->centroid); SF_FREE(db->box); SF_FREE(db->intention); SF_FREE(db->id);
    memset(db, 0, sizeof *db);
}

#endif /* !SF_NO_FLOW && !SF_NO_DATASETS */

/* ============================================================================================== */
/* === pictures ================================================================================= */
/* ============================================================================================== */
#ifndef SF_NO_PICTURES

SFDEF sf_result sf_image_alloc(sf_context *ctx, sf_image *img, int width, int height, int channels)
{
    memset(img, 0, sizeof *img);
    if (width < 1 || height < 1 || width > SF_IMAGE_MAX_SIDE || height > SF_IMAGE_MAX_SIDE)
        return sf_error(ctx, SF_ERR_RANGE, "image: size %d x %d is outside 1 .. %d", width, height, SF_IMAGE_MAX_SIDE);
    if (channels != 1 && channels != 3 && channels != 4)
        return sf_error(ctx, SF_ERR_INVALID, "image: %d channels (1, 3 or 4)", channels);
    img->pixels = (unsigned char *)sf__alloc(ctx, (size_t)width * height * channels, 1);
    if (!img->pixels) return SF_ERR_NOMEM;
    memset(img->pixels, 0, (size_t)width * height * channels);
    img->width = width;
    img->height = height;
    img->channels = channels;
    return SF_OK;
}

SFDEF void sf_image_free(sf_image *img)
{
    if (img) { SF_FREE(img->pixels); memset(img, 0, sizeof *img); }
}

/* --- PNG: CRC-32, Adler-32, deflate with fixed codes ------------------------------------------- */
static void sf__crc_table(uint32_t t[256])
{
    uint32_t n, c;
    int k;
    for (n = 0; n < 256; n++) {
        c = n;
        for (k = 0; k < 8; k++) c = c & 1 ? 0xEDB88320u ^ (c >> 1) : c >> 1;
        t[n] = c;
    }
}
static uint32_t sf__crc_update(const uint32_t t[256], uint32_t crc, const unsigned char *p, size_t n)
{
    size_t i;
    for (i = 0; i < n; i++) crc = t[(crc ^ p[i]) & 0xFF] ^ (crc >> 8);
    return crc;
}

typedef struct sf__bits {
    unsigned char *buf;
    size_t n, cap;
    uint32_t acc;
    int nbits;
    int failed;
} sf__bits;
static void sf__bits_reserve(sf__bits *b, size_t more)
{
    if (b->failed || b->n + more <= b->cap) return;
    {
        size_t cap = b->cap ? b->cap : 4096;
        unsigned char *nb;
        while (cap < b->n + more) cap *= 2;
        nb = (unsigned char *)SF_REALLOC(b->buf, cap);
        if (!nb) { b->failed = 1; return; }
        b->buf = nb;
        b->cap = cap;
    }
}
/* n <= 24 bits, least significant first (deflate's bit order) */
static void sf__bits_put(sf__bits *b, uint32_t v, int n)
{
    b->acc |= v << b->nbits;
    b->nbits += n;
    while (b->nbits >= 8) {
        if (b->n == b->cap) sf__bits_reserve(b, 1);
        if (b->failed) return;
        b->buf[b->n++] = (unsigned char)b->acc;
        b->acc >>= 8;
        b->nbits -= 8;
    }
}
static uint32_t sf__bit_reverse(uint32_t v, int n)
{
    uint32_t r = 0;
    int i;
    for (i = 0; i < n; i++) { r = (r << 1) | (v & 1); v >>= 1; }
    return r;
}
/* a literal/length symbol in the fixed code (RFC 1951 3.2.6), Huffman bits most significant first */
static void sf__deflate_sym(sf__bits *b, int s)
{
    if (s < 144) sf__bits_put(b, sf__bit_reverse(0x30u + (uint32_t)s, 8), 8);
    else if (s < 256) sf__bits_put(b, sf__bit_reverse(0x190u + (uint32_t)(s - 144), 9), 9);
    else if (s < 280) sf__bits_put(b, sf__bit_reverse((uint32_t)(s - 256), 7), 7);
    else sf__bits_put(b, sf__bit_reverse(0xC0u + (uint32_t)(s - 280), 8), 8);
}
static const unsigned short sf__len_base[29] = {3, 4, 5, 6, 7, 8, 9, 10, 11, 13, 15, 17, 19, 23, 27, 31, 35, 43, 51, 59,
                                                67, 83, 99, 115, 131, 163, 195, 227, 258};
static const unsigned char sf__len_extra[29] = {0, 0, 0, 0, 0, 0, 0, 0, 1, 1, 1, 1, 2, 2, 2, 2, 3, 3, 3, 3, 4, 4, 4, 4, 5, 5, 5, 5, 0};
static const unsigned short sf__dist_base[30] = {1, 2, 3, 4, 5, 7, 9, 13, 17, 25, 33, 49, 65, 97, 129, 193, 257, 385, 513, 769,
                                                 1025, 1537, 2049, 3073, 4097, 6145, 8193, 12289, 16385, 24577};
static const unsigned char sf__dist_extra[30] = {0, 0, 0, 0, 1, 1, 2, 2, 3, 3, 4, 4, 5, 5, 6, 6, 7, 7, 8, 8, 9, 9, 10, 10, 11, 11, 12, 12, 13, 13};
static int sf__len_code(int len);
static int sf__dist_code(int dist);
static void sf__deflate_match(sf__bits *b, int len, int dist)
{
    int i = sf__len_code(len), d = sf__dist_code(dist);
    sf__deflate_sym(b, 257 + i);
    if (sf__len_extra[i]) sf__bits_put(b, (uint32_t)(len - sf__len_base[i]), sf__len_extra[i]);
    sf__bits_put(b, sf__bit_reverse((uint32_t)d, 5), 5);
    if (sf__dist_extra[d]) sf__bits_put(b, (uint32_t)(dist - sf__dist_base[d]), sf__dist_extra[d]);
}

#define SF__ZWIN 32768
#define SF__ZHASH 32768
#define SF__ZCHAIN 16
#define SF__ZBLOCK 65536         /* tokens a block */

/* One LZ77 token: a literal (dist 0, len = the byte) or a match (len 3..258, dist 1..32768). */
typedef struct sf__ztoken { uint16_t len, dist; } sf__ztoken;

static int sf__len_code(int len)
{
    int i = 0;
    while (i < 28 && sf__len_base[i + 1] <= len) i++;
    return i;
}
static int sf__dist_code(int dist)
{
    int d = 0;
    while (d < 29 && sf__dist_base[d + 1] <= dist) d++;
    return d;
}

/* Huffman code lengths for n symbols of the given frequencies, at most `limit` bits: Huffman's
   merging for the depths, then the lengths over `limit` folded back while keeping Kraft's sum at
   one (the most frequent symbols keep the shortest codes). Symbols of frequency 0 get 0; a single
   used symbol gets length 1. */
static void sf__huff_lengths(const uint32_t *freq, int n, int limit, unsigned char *len)
{
    int sym[320], parent[640], active[640], n_used = 0, n_nodes, i, k;
    uint32_t weight[640];
    int count[32];
    memset(len, 0, (size_t)n);
    for (i = 0; i < n; i++) if (freq[i]) sym[n_used++] = i;
    if (n_used == 0) return;
    if (n_used == 1) { len[sym[0]] = 1; return; }
    for (i = 0; i < n_used; i++) { weight[i] = freq[sym[i]]; active[i] = 1; parent[i] = -1; }
    n_nodes = n_used;
    for (k = 0; k < n_used - 1; k++) {   /* join the two lightest (n <= 286: quadratic is fine) */
        int a = -1, b = -1;
        for (i = 0; i < n_nodes; i++) {
            if (!active[i]) continue;
            if (a < 0 || weight[i] < weight[a]) { b = a; a = i; }
            else if (b < 0 || weight[i] < weight[b]) b = i;
        }
        weight[n_nodes] = weight[a] + weight[b];
        active[n_nodes] = 1;
        parent[n_nodes] = -1;
        active[a] = active[b] = 0;
        parent[a] = parent[b] = n_nodes;
        n_nodes++;
    }
    memset(count, 0, sizeof count);
    for (i = 0; i < n_used; i++) {
        int d = 0, p = i;
        while (parent[p] >= 0) { p = parent[p]; d++; }
        count[d > 31 ? 31 : d]++;
    }
    /* fold lengths beyond the limit in, then repair Kraft's inequality */
    {
        uint32_t total = 0;
        for (i = limit + 1; i < 32; i++) { count[limit] += count[i]; count[i] = 0; }
        for (i = 1; i <= limit; i++) total += (uint32_t)count[i] << (limit - i);
        while (total > (1u << limit)) {
            count[limit]--;
            for (i = limit - 1; i > 0; i--)
                if (count[i]) { count[i]--; count[i + 1] += 2; break; }
            total--;
        }
    }
    /* the shortest lengths to the most frequent symbols */
    for (i = 1; i < n_used; i++) {      /* insertion sort by frequency, descending (stable) */
        int s = sym[i], j = i - 1;
        while (j >= 0 && freq[sym[j]] < freq[s]) { sym[j + 1] = sym[j]; j--; }
        sym[j + 1] = s;
    }
    for (i = 1, k = 0; i <= limit; i++) {
        int c;
        for (c = 0; c < count[i]; c++) len[sym[k++]] = (unsigned char)i;
    }
}

/* canonical codes (RFC 1951 3.2.2), bit-reversed for deflate's LSB-first output */
static void sf__huff_codes(const unsigned char *len, int n, uint16_t *code)
{
    int count[16] = {0}, next[16], i, c = 0;
    for (i = 0; i < n; i++) count[len[i]]++;
    count[0] = 0;
    for (i = 1; i < 16; i++) { c = (c + count[i - 1]) << 1; next[i] = c; }
    for (i = 0; i < n; i++)
        if (len[i]) code[i] = (uint16_t)sf__bit_reverse((uint32_t)next[len[i]]++, len[i]);
}

/* Writes one block of tokens with dynamic codes or the fixed ones, whichever is smaller. */
static void sf__deflate_block(sf__bits *out, const sf__ztoken *tok, int n_tok, int final)
{
    static const unsigned char cl_order[19] = {16, 17, 18, 0, 8, 7, 9, 6, 10, 5, 11, 4, 12, 3, 13, 2, 14, 1, 15};
    uint32_t lfreq[286], dfreq[30], cfreq[19];
    unsigned char llen[286], dlen[30], clen[19], lens[316], rle[316], rle_extra[316];
    uint16_t lcode[286], dcode[30], ccode[19];
    int i, hlit, hdist, hclen, n_lens, n_rle = 0;
    uint64_t dyn_bits = 17, fix_bits = 3;
    memset(lfreq, 0, sizeof lfreq);
    memset(dfreq, 0, sizeof dfreq);
    memset(cfreq, 0, sizeof cfreq);
    for (i = 0; i < n_tok; i++) {
        if (tok[i].dist == 0) lfreq[tok[i].len]++;
        else { lfreq[257 + sf__len_code(tok[i].len)]++; dfreq[sf__dist_code(tok[i].dist)]++; }
    }
    lfreq[256] = 1;
    sf__huff_lengths(lfreq, 286, 15, llen);
    sf__huff_lengths(dfreq, 30, 15, dlen);
    {   /* a block without matches still needs one distance code; two keep the code complete */
        int used = 0;
        for (i = 0; i < 30; i++) used += dlen[i] != 0;
        if (used < 2) { if (!dlen[0]) dlen[0] = 1; if (!dlen[1]) dlen[1] = 1; if (used == 1) for (i = 2; i < 30; i++) if (dlen[i]) { dlen[i] = 1; dlen[1] = 0; } }
    }
    for (hlit = 286; hlit > 257 && !llen[hlit - 1]; hlit--) {}
    for (hdist = 30; hdist > 1 && !dlen[hdist - 1]; hdist--) {}
    n_lens = hlit + hdist;
    memcpy(lens, llen, (size_t)hlit);
    memcpy(lens + hlit, dlen, (size_t)hdist);
    /* run-length code the lengths: 16 repeats the last 3-6 times, 17/18 give 3-10/11-138 zeros */
    for (i = 0; i < n_lens;) {
        int run = 1;
        while (i + run < n_lens && lens[i + run] == lens[i]) run++;
        if (lens[i] == 0 && run >= 3) {
            int r = run > 138 ? 138 : run;
            rle[n_rle] = (unsigned char)(r >= 11 ? 18 : 17);
            rle_extra[n_rle++] = (unsigned char)(r >= 11 ? r - 11 : r - 3);
            i += r;
        } else if (lens[i] != 0 && run >= 4) {
            int r = run - 1 > 6 ? 6 : run - 1;
            rle[n_rle] = lens[i]; rle_extra[n_rle++] = 0;
            rle[n_rle] = 16; rle_extra[n_rle++] = (unsigned char)(r - 3);
            i += 1 + r;
        } else {
            rle[n_rle] = lens[i]; rle_extra[n_rle++] = 0;
            i++;
        }
    }
    for (i = 0; i < n_rle; i++) cfreq[rle[i]]++;
    sf__huff_lengths(cfreq, 19, 7, clen);
    for (hclen = 19; hclen > 4 && !clen[cl_order[hclen - 1]]; hclen--) {}
    /* the cost of each way */
    dyn_bits += 3 * (uint64_t)hclen;
    for (i = 0; i < n_rle; i++) dyn_bits += clen[rle[i]] + (rle[i] == 16 ? 2 : rle[i] == 17 ? 3 : rle[i] == 18 ? 7 : 0);
    for (i = 0; i < 286; i++) {
        uint64_t extra = i >= 257 ? sf__len_extra[i - 257] : 0;
        int fixed_len = i < 144 ? 8 : i < 256 ? 9 : i < 280 ? 7 : 8;
        dyn_bits += lfreq[i] * (llen[i] + extra);
        fix_bits += lfreq[i] * (fixed_len + extra);
    }
    for (i = 0; i < 30; i++) {
        dyn_bits += dfreq[i] * (uint64_t)(dlen[i] + sf__dist_extra[i]);
        fix_bits += dfreq[i] * (uint64_t)(5 + sf__dist_extra[i]);
    }
    sf__bits_put(out, final ? 1u : 0u, 1);
    if (fix_bits <= dyn_bits) {
        sf__bits_put(out, 1, 2);
        for (i = 0; i < n_tok; i++) {
            if (tok[i].dist == 0) sf__deflate_sym(out, tok[i].len);
            else sf__deflate_match(out, tok[i].len, tok[i].dist);
        }
        sf__deflate_sym(out, 256);
        return;
    }
    sf__bits_put(out, 2, 2);
    sf__bits_put(out, (uint32_t)(hlit - 257), 5);
    sf__bits_put(out, (uint32_t)(hdist - 1), 5);
    sf__bits_put(out, (uint32_t)(hclen - 4), 4);
    for (i = 0; i < hclen; i++) sf__bits_put(out, clen[cl_order[i]], 3);
    sf__huff_codes(clen, 19, ccode);
    for (i = 0; i < n_rle; i++) {
        sf__bits_put(out, ccode[rle[i]], clen[rle[i]]);
        if (rle[i] == 16) sf__bits_put(out, rle_extra[i], 2);
        else if (rle[i] == 17) sf__bits_put(out, rle_extra[i], 3);
        else if (rle[i] == 18) sf__bits_put(out, rle_extra[i], 7);
    }
    sf__huff_codes(llen, 286, lcode);
    sf__huff_codes(dlen, 30, dcode);
    for (i = 0; i < n_tok; i++) {
        if (tok[i].dist == 0) sf__bits_put(out, lcode[tok[i].len], llen[tok[i].len]);
        else {
            int lc = sf__len_code(tok[i].len), dc = sf__dist_code(tok[i].dist);
            sf__bits_put(out, lcode[257 + lc], llen[257 + lc]);
            if (sf__len_extra[lc]) sf__bits_put(out, (uint32_t)(tok[i].len - sf__len_base[lc]), sf__len_extra[lc]);
            sf__bits_put(out, dcode[dc], dlen[dc]);
            if (sf__dist_extra[dc]) sf__bits_put(out, (uint32_t)(tok[i].dist - sf__dist_base[dc]), sf__dist_extra[dc]);
        }
    }
    sf__bits_put(out, lcode[256], llen[256]);
}

/* The longest earlier match of data[i..] (at least 3 bytes) along the hash chain; 0 if none. */
static int sf__zmatch(const unsigned char *data, size_t n, size_t i, const int32_t *head, const int32_t *prev, int *dist)
{
    int32_t cand;
    int chain = SF__ZCHAIN, best = 0;
    size_t max_len = n - i < 258 ? n - i : 258;
    if (i + 3 > n) return 0;
    cand = head[((((uint32_t)data[i] << 16 | (uint32_t)data[i + 1] << 8 | data[i + 2]) * 2654435761u) >> 17)];
    while (cand >= 0 && i - (size_t)cand <= SF__ZWIN - 1 && chain-- > 0) {
        const unsigned char *p = data + cand, *q = data + i;
        if (p[best] == q[best] && p[0] == q[0]) {
            size_t l = 0;
            while (l < max_len && p[l] == q[l]) l++;
            if ((int)l > best) { best = (int)l; *dist = (int)(i - (size_t)cand); if (l == max_len) break; }
        }
        {
            int32_t nx = prev[cand & (SF__ZWIN - 1)];
            if (nx >= cand) break;      /* the slot was reused by a newer position */
            cand = nx;
        }
    }
    return best >= 3 ? best : 0;
}

/* Puts every position before `end` (not yet in) at the head of its hash chain. */
static void sf__zinsert(const unsigned char *data, size_t n, size_t *inserted, size_t end, int32_t *head, int32_t *prev)
{
    size_t p;
    for (p = *inserted; p < end && p + 3 <= n; p++) {
        uint32_t h = (((uint32_t)data[p] << 16 | (uint32_t)data[p + 1] << 8 | data[p + 2]) * 2654435761u) >> 17;
        prev[p & (SF__ZWIN - 1)] = head[h];
        head[h] = (int32_t)p;
    }
    *inserted = end;
}

/* zlib stream of data: LZ77 over hash chains with one step of lazy matching, in blocks of
   SF__ZBLOCK tokens, each with its own dynamic Huffman codes (or the fixed ones when smaller) */
static sf_result sf__zlib_compress(sf_context *ctx, const unsigned char *data, size_t n, sf__bits *out)
{
    int32_t *head = (int32_t *)sf__alloc(ctx, SF__ZHASH, sizeof(int32_t));
    int32_t *prev = (int32_t *)sf__alloc(ctx, SF__ZWIN, sizeof(int32_t));
    sf__ztoken *tok = (sf__ztoken *)sf__alloc(ctx, SF__ZBLOCK + 2, sizeof(sf__ztoken));
    uint32_t a = 1, bsum = 0;
    size_t i, k, inserted = 0;
    int n_tok = 0;
    if (!head || !prev || !tok) { SF_FREE(head); SF_FREE(prev); SF_FREE(tok); return SF_ERR_NOMEM; }
    for (k = 0; k < SF__ZHASH; k++) head[k] = -1;
    sf__bits_reserve(out, n / 3 + 64);
    sf__bits_put(out, 0x78, 8);
    sf__bits_put(out, 0x5E, 8);            /* 32 KB window; (0x78 << 8 | 0x5E) % 31 == 0 */
    i = 0;
    while (i < n) {
        int dist = 0, len = sf__zmatch(data, n, i, head, prev, &dist);
        if (len > 0 && len < 16 && i + 1 < n) {
            /* lazy: a longer match one byte on wins, and this byte goes out as a literal */
            int dist2 = 0, len2;
            sf__zinsert(data, n, &inserted, i + 1, head, prev);
            len2 = sf__zmatch(data, n, i + 1, head, prev, &dist2);
            if (len2 > len) { tok[n_tok].len = data[i]; tok[n_tok].dist = 0; n_tok++; i++; len = len2; dist = dist2; }
        }
        if (len > 0) {
            tok[n_tok].len = (uint16_t)len; tok[n_tok].dist = (uint16_t)dist; n_tok++;
            i += (size_t)len;
        } else {
            tok[n_tok].len = data[i]; tok[n_tok].dist = 0; n_tok++;
            i++;
        }
        sf__zinsert(data, n, &inserted, i, head, prev);
        if (n_tok >= SF__ZBLOCK) { sf__deflate_block(out, tok, n_tok, i >= n); n_tok = 0; if (out->failed) break; }
    }
    if (n_tok > 0 || n == 0) sf__deflate_block(out, tok, n_tok, 1);
    if (out->nbits > 0) sf__bits_put(out, 0, 8 - out->nbits);
    /* Adler-32, summed in runs of 5552 bytes (the largest that cannot overflow 32 bits) */
    for (i = 0; i < n;) {
        size_t end = n - i > 5552 ? i + 5552 : n;
        for (; i < end; i++) { a += data[i]; bsum += a; }
        a %= 65521u;
        bsum %= 65521u;
    }
    sf__bits_put(out, (bsum >> 8) & 0xFF, 8);
    sf__bits_put(out, bsum & 0xFF, 8);
    sf__bits_put(out, (a >> 8) & 0xFF, 8);
    sf__bits_put(out, a & 0xFF, 8);
    SF_FREE(head);
    SF_FREE(prev);
    SF_FREE(tok);
    if (out->failed) return sf_error(ctx, SF_ERR_NOMEM, "png: out of memory compressing");
    return SF_OK;
}

static int sf__png_chunk(sf_write_fn fn, void *user, const uint32_t crc_t[256], const char *type, const unsigned char *data,
                         size_t n)
{
    unsigned char hdr[8], tail[4];
    uint32_t crc;
    hdr[0] = (unsigned char)(n >> 24); hdr[1] = (unsigned char)(n >> 16); hdr[2] = (unsigned char)(n >> 8); hdr[3] = (unsigned char)n;
    memcpy(hdr + 4, type, 4);
    crc = sf__crc_update(crc_t, 0xFFFFFFFFu, hdr + 4, 4);
    crc = sf__crc_update(crc_t, crc, data, n) ^ 0xFFFFFFFFu;
    tail[0] = (unsigned char)(crc >> 24); tail[1] = (unsigned char)(crc >> 16); tail[2] = (unsigned char)(crc >> 8); tail[3] = (unsigned char)crc;
    return fn(user, hdr, 8) || (n && fn(user, data, n)) || fn(user, tail, 4);
}

SFDEF sf_result sf_png_write_to_func(sf_context *ctx, sf_write_fn fn, void *user, int width, int height, int channels,
                                     const unsigned char *pixels, int stride)
{
    static const unsigned char sig[8] = {137, 80, 78, 71, 13, 10, 26, 10};
    uint32_t crc_t[256];
    unsigned char ihdr[13], *filtered, *trial;
    size_t row, rowbytes, y;
    sf__bits z;
    sf_result r;
    int f, x;
    if (!fn || !pixels) return sf_error(ctx, SF_ERR_INVALID, "png: no pixels or no writer");
    if (width < 1 || height < 1 || width > SF_IMAGE_MAX_SIDE || height > SF_IMAGE_MAX_SIDE)
        return sf_error(ctx, SF_ERR_RANGE, "png: size %d x %d is outside 1 .. %d", width, height, SF_IMAGE_MAX_SIDE);
    if (channels != 1 && channels != 3 && channels != 4) return sf_error(ctx, SF_ERR_INVALID, "png: %d channels (1, 3 or 4)", channels);
    rowbytes = (size_t)width * channels;
    if (stride == 0) stride = (int)rowbytes;
    if (stride < 0 || (size_t)stride < rowbytes) return sf_error(ctx, SF_ERR_INVALID, "png: stride %d is less than a row", stride);
    row = rowbytes + 1;
    filtered = (unsigned char *)sf__alloc(ctx, row * (size_t)height + 5 * row, 1);
    if (!filtered) return SF_ERR_NOMEM;
    trial = filtered + row * (size_t)height;
    /* per row the filter whose output has the smallest sum of |signed bytes| (libpng's heuristic);
       each filter is one plain loop (a switch per byte cost twice as much) */
    for (y = 0; y < (size_t)height; y++) {
        const unsigned char *cur = pixels + y * (size_t)stride, *up = y ? cur - stride : NULL;
        long cost[5] = {0, 0, 0, 0, 0}, best_cost;
        int best = 0, n = (int)rowbytes, ch = channels;
        unsigned char *t0 = trial, *t1 = trial + row, *t2 = trial + 2 * row, *t3 = trial + 3 * row, *t4 = trial + 4 * row;
#define SF__COST(o) ((o) < 128 ? (long)(o) : 256L - (long)(o))
        for (x = 0; x < n; x++) {
            int v = cur[x], a = x >= ch ? cur[x - ch] : 0, b = up ? up[x] : 0, c = up && x >= ch ? up[x - ch] : 0;
            int pp = a + b - c, pa = abs(pp - a), pb = abs(pp - b), pc = abs(pp - c);
            unsigned char o0 = (unsigned char)v, o1 = (unsigned char)(v - a), o2 = (unsigned char)(v - b);
            unsigned char o3 = (unsigned char)(v - ((a + b) >> 1));
            unsigned char o4 = (unsigned char)(v - (pa <= pb && pa <= pc ? a : pb <= pc ? b : c));
            t0[1 + x] = o0; t1[1 + x] = o1; t2[1 + x] = o2; t3[1 + x] = o3; t4[1 + x] = o4;
            cost[0] += SF__COST(o0); cost[1] += SF__COST(o1); cost[2] += SF__COST(o2); cost[3] += SF__COST(o3); cost[4] += SF__COST(o4);
        }
#undef SF__COST
        best_cost = cost[0];
        for (f = 1; f < 5; f++) if (cost[f] < best_cost) { best_cost = cost[f]; best = f; }
        trial[(size_t)best * row] = (unsigned char)best;
        memcpy(filtered + y * row, trial + (size_t)best * row, row);
    }
    memset(&z, 0, sizeof z);
    r = sf__zlib_compress(ctx, filtered, row * (size_t)height, &z);
    SF_FREE(filtered);
    if (r != SF_OK) { SF_FREE(z.buf); return r; }
    sf__crc_table(crc_t);
    ihdr[0] = (unsigned char)(width >> 24); ihdr[1] = (unsigned char)(width >> 16); ihdr[2] = (unsigned char)(width >> 8); ihdr[3] = (unsigned char)width;
    ihdr[4] = (unsigned char)(height >> 24); ihdr[5] = (unsigned char)(height >> 16); ihdr[6] = (unsigned char)(height >> 8); ihdr[7] = (unsigned char)height;
    ihdr[8] = 8;                                                  /* bit depth */
    ihdr[9] = (unsigned char)(channels == 1 ? 0 : channels == 3 ? 2 : 6);   /* gray, RGB, RGBA */
    ihdr[10] = ihdr[11] = ihdr[12] = 0;                           /* deflate, adaptive filters, no interlace */
    if (fn(user, sig, 8) || sf__png_chunk(fn, user, crc_t, "IHDR", ihdr, 13) ||
        sf__png_chunk(fn, user, crc_t, "IDAT", z.buf, z.n) || sf__png_chunk(fn, user, crc_t, "IEND", NULL, 0)) {
        SF_FREE(z.buf);
        return sf_error(ctx, SF_ERR_IO, "png: write failed");
    }
    SF_FREE(z.buf);
    return SF_OK;
}

SFDEF sf_result sf_image_png_to_func(sf_context *ctx, const sf_image *img, sf_write_fn fn, void *user)
{
    if (!img || !img->pixels) return sf_error(ctx, SF_ERR_INVALID, "png: empty image");
    return sf_png_write_to_func(ctx, fn, user, img->width, img->height, img->channels, img->pixels, 0);
}

#ifndef SF_NO_STDIO
typedef struct sf__png_args { int w, h, c, stride; const unsigned char *px; } sf__png_args;
static sf_result sf__produce_png(sf_context *ctx, sf_write_fn fn, void *fn_user, void *user)
{
    const sf__png_args *a = (const sf__png_args *)user;
    return sf_png_write_to_func(ctx, fn, fn_user, a->w, a->h, a->c, a->px, a->stride);
}
SFDEF sf_result sf_png_write(sf_context *ctx, const char *path, int width, int height, int channels,
                             const unsigned char *pixels, int stride)
{
    sf__png_args a;
    a.w = width; a.h = height; a.c = channels; a.stride = stride; a.px = pixels;
    if (!pixels) return sf_error(ctx, SF_ERR_INVALID, "%s: no pixels", path);
    return sf_write_file_atomic(ctx, path, sf__produce_png, &a);
}
SFDEF sf_result sf_image_save_png(sf_context *ctx, const char *path, const sf_image *img)
{
    if (!img || !img->pixels) return sf_error(ctx, SF_ERR_INVALID, "%s: empty image", path);
    return sf_png_write(ctx, path, img->width, img->height, img->channels, img->pixels, 0);
}
#endif

/* --- color maps -------------------------------------------------------------------------------- */
SFDEF void sf_colormap_viridis(float t, unsigned char rgb[3])
{
    /* matplotlib's viridis at t = 0, 1/9, ..., 1 */
    static const unsigned char k[10][3] = {{68, 1, 84}, {72, 40, 120}, {62, 73, 137}, {49, 104, 142}, {38, 130, 142},
                                           {31, 158, 137}, {53, 183, 121}, {110, 206, 88}, {181, 222, 43}, {253, 231, 37}};
    float s;
    int i, c;
    if (!(t == t)) { rgb[0] = rgb[1] = rgb[2] = 128; return; }
    if (t < 0.0f) t = 0.0f;
    if (t > 1.0f) t = 1.0f;
    s = t * 9.0f;
    i = (int)s;
    if (i > 8) i = 8;
    s -= (float)i;
    for (c = 0; c < 3; c++) rgb[c] = (unsigned char)(k[i][c] + s * ((float)k[i + 1][c] - (float)k[i][c]) + 0.5f);
}

SFDEF void sf_colormap_xyz(const float p[3], const sf_cube *cube, unsigned char rgb[3])
{
    int c;
    for (c = 0; c < 3; c++) {
        float ext = cube->hi[c] - cube->lo[c], u = ext > 0.0f ? (p[c] - cube->lo[c]) / ext : 0.5f;
        if (!(u >= 0.0f)) u = 0.0f;
        if (u > 1.0f) u = 1.0f;
        rgb[c] = (unsigned char)(40.0f + 200.0f * u + 0.5f);   /* away from black and white: shading stays visible */
    }
}

static sf_result sf__mesh_colors(sf_context *ctx, sf_mesh *m)
{
    if (!m || m->n_vertices <= 0 || !m->positions) return sf_error(ctx, SF_ERR_INVALID, "colors: empty mesh");
    if (!m->colors) {
        m->colors = (unsigned char *)sf__alloc(ctx, (size_t)m->n_vertices, 4);
        if (!m->colors) return SF_ERR_NOMEM;
    }
    return SF_OK;
}

SFDEF sf_result sf_mesh_color_by_xyz(sf_context *ctx, sf_mesh *m, const sf_cube *cube)
{
    sf_cube own;
    int v;
    sf_result r = sf__mesh_colors(ctx, m);
    if (r != SF_OK) return r;
    if (!cube) {
        if ((r = sf_shape_cube(ctx, m->positions, m->n_vertices, -1.0f, &own)) != SF_OK) return r;
        cube = &own;
    }
    for (v = 0; v < m->n_vertices; v++) {
        sf_colormap_xyz(m->positions + 3 * (size_t)v, cube, m->colors + 4 * (size_t)v);
        m->colors[4 * (size_t)v + 3] = 255;
    }
    return SF_OK;
}

SFDEF sf_result sf_mesh_color_by_normal(sf_context *ctx, sf_mesh *m)
{
    int v, c;
    sf_result r = sf__mesh_colors(ctx, m);
    if (r != SF_OK) return r;
    if (!m->normals && (r = sf_mesh_compute_normals(ctx, m)) != SF_OK) return r;
    for (v = 0; v < m->n_vertices; v++) {
        for (c = 0; c < 3; c++) {
            float n = m->normals[3 * (size_t)v + c];
            m->colors[4 * (size_t)v + c] = (unsigned char)(127.5f + 127.0f * (n > 1.0f ? 1.0f : n < -1.0f ? -1.0f : n));
        }
        m->colors[4 * (size_t)v + 3] = 255;
    }
    return SF_OK;
}

SFDEF sf_result sf_mesh_color_by_values(sf_context *ctx, sf_mesh *m, const float *values, float lo, float hi)
{
    int v;
    sf_result r;
    if (!values) return sf_error(ctx, SF_ERR_INVALID, "colors: no values");
    if ((r = sf__mesh_colors(ctx, m)) != SF_OK) return r;
    if (lo == hi) {
        int any = 0;
        for (v = 0; v < m->n_vertices; v++)
            if (isfinite(values[v])) {
                if (!any || values[v] < lo) lo = values[v];
                if (!any || values[v] > hi) hi = values[v];
                any = 1;
            }
    }
    for (v = 0; v < m->n_vertices; v++) {
        float t = hi > lo ? (values[v] - lo) / (hi - lo) : 0.0f;
        sf_colormap_viridis(isfinite(values[v]) ? t : NAN, m->colors + 4 * (size_t)v);
        m->colors[4 * (size_t)v + 3] = 255;
    }
    return SF_OK;
}

/* --- text -------------------------------------------------------------------------------------- */
/* 5 x 7 glyphs, one byte a row (bit 4 the left column): digits, letters, signs */
static const char sf__font_chars[] = "0123456789ABCDEFGHIJKLMNOPQRSTUVWXYZ.-+:/%()=,_";
static const unsigned char sf__font_rows[][7] = {
    {0x0E, 0x11, 0x13, 0x15, 0x19, 0x11, 0x0E}, {0x04, 0x0C, 0x04, 0x04, 0x04, 0x04, 0x0E}, {0x0E, 0x11, 0x01, 0x02, 0x04, 0x08, 0x1F},
    {0x1F, 0x02, 0x04, 0x02, 0x01, 0x11, 0x0E}, {0x02, 0x06, 0x0A, 0x12, 0x1F, 0x02, 0x02}, {0x1F, 0x10, 0x1E, 0x01, 0x01, 0x11, 0x0E},
    {0x06, 0x08, 0x10, 0x1E, 0x11, 0x11, 0x0E}, {0x1F, 0x01, 0x02, 0x04, 0x08, 0x08, 0x08}, {0x0E, 0x11, 0x11, 0x0E, 0x11, 0x11, 0x0E},
    {0x0E, 0x11, 0x11, 0x0F, 0x01, 0x02, 0x0C}, {0x0E, 0x11, 0x11, 0x1F, 0x11, 0x11, 0x11}, {0x1E, 0x11, 0x11, 0x1E, 0x11, 0x11, 0x1E},
    {0x0E, 0x11, 0x10, 0x10, 0x10, 0x11, 0x0E}, {0x1C, 0x12, 0x11, 0x11, 0x11, 0x12, 0x1C}, {0x1F, 0x10, 0x10, 0x1E, 0x10, 0x10, 0x1F},
    {0x1F, 0x10, 0x10, 0x1E, 0x10, 0x10, 0x10}, {0x0E, 0x11, 0x10, 0x17, 0x11, 0x11, 0x0F}, {0x11, 0x11, 0x11, 0x1F, 0x11, 0x11, 0x11},
    {0x0E, 0x04, 0x04, 0x04, 0x04, 0x04, 0x0E}, {0x07, 0x02, 0x02, 0x02, 0x02, 0x12, 0x0C}, {0x11, 0x12, 0x14, 0x18, 0x14, 0x12, 0x11},
    {0x10, 0x10, 0x10, 0x10, 0x10, 0x10, 0x1F}, {0x11, 0x1B, 0x15, 0x15, 0x11, 0x11, 0x11}, {0x11, 0x11, 0x19, 0x15, 0x13, 0x11, 0x11},
    {0x0E, 0x11, 0x11, 0x11, 0x11, 0x11, 0x0E}, {0x1E, 0x11, 0x11, 0x1E, 0x10, 0x10, 0x10}, {0x0E, 0x11, 0x11, 0x11, 0x15, 0x12, 0x0D},
    {0x1E, 0x11, 0x11, 0x1E, 0x14, 0x12, 0x11}, {0x0F, 0x10, 0x10, 0x0E, 0x01, 0x01, 0x1E}, {0x1F, 0x04, 0x04, 0x04, 0x04, 0x04, 0x04},
    {0x11, 0x11, 0x11, 0x11, 0x11, 0x11, 0x0E}, {0x11, 0x11, 0x11, 0x11, 0x11, 0x0A, 0x04}, {0x11, 0x11, 0x11, 0x15, 0x15, 0x15, 0x0A},
    {0x11, 0x11, 0x0A, 0x04, 0x0A, 0x11, 0x11}, {0x11, 0x11, 0x11, 0x0A, 0x04, 0x04, 0x04}, {0x1F, 0x01, 0x02, 0x04, 0x08, 0x10, 0x1F},
    {0x00, 0x00, 0x00, 0x00, 0x00, 0x0C, 0x0C}, {0x00, 0x00, 0x00, 0x1F, 0x00, 0x00, 0x00}, {0x00, 0x04, 0x04, 0x1F, 0x04, 0x04, 0x00},
    {0x00, 0x0C, 0x0C, 0x00, 0x0C, 0x0C, 0x00}, {0x01, 0x01, 0x02, 0x04, 0x08, 0x10, 0x10}, {0x18, 0x19, 0x02, 0x04, 0x08, 0x13, 0x03},
    {0x02, 0x04, 0x08, 0x08, 0x08, 0x04, 0x02}, {0x08, 0x04, 0x02, 0x02, 0x02, 0x04, 0x08}, {0x00, 0x00, 0x1F, 0x00, 0x1F, 0x00, 0x00},
    {0x00, 0x00, 0x00, 0x00, 0x0C, 0x04, 0x08}, {0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x1F}};

static void sf__image_set(sf_image *img, int x, int y, const unsigned char rgb[3])
{
    unsigned char *p;
    int c;
    if (x < 0 || y < 0 || x >= img->width || y >= img->height) return;
    p = img->pixels + ((size_t)y * img->width + x) * img->channels;
    if (img->channels == 1) { p[0] = (unsigned char)((rgb[0] * 77 + rgb[1] * 150 + rgb[2] * 29) >> 8); return; }
    for (c = 0; c < 3; c++) p[c] = rgb[c];
    if (img->channels == 4) p[3] = 255;
}

SFDEF void sf_image_text(sf_image *img, int x, int y, int scale, const char *text, const unsigned char rgb[3])
{
    int i, r, c, a, b;
    if (!img || !img->pixels || !text) return;
    if (scale < 1) scale = 1;
    for (i = 0; text[i]; i++) {
        int ch = text[i] >= 'a' && text[i] <= 'z' ? text[i] - 32 : (unsigned char)text[i];
        const char *at = ch ? strchr(sf__font_chars, ch) : NULL;
        if (at)
            for (r = 0; r < 7; r++)
                for (c = 0; c < 5; c++)
                    if (sf__font_rows[at - sf__font_chars][r] & (0x10 >> c))
                        for (a = 0; a < scale; a++)
                            for (b = 0; b < scale; b++) sf__image_set(img, x + (6 * i + c) * scale + b, y + r * scale + a, rgb);
    }
}

SFDEF void sf_image_colorbar(sf_image *img, int x, int y, int w, int h, float lo, float hi)
{
    static const unsigned char ink[3] = {40, 40, 40};
    char label[32];
    int i, j;
    if (!img || !img->pixels || w < 1 || h < 2) return;
    for (j = 0; j < h; j++) {
        unsigned char rgb[3];
        sf_colormap_viridis(1.0f - (float)j / (float)(h - 1), rgb);
        for (i = 0; i < w; i++) sf__image_set(img, x + i, y + j, rgb);
    }
    snprintf(label, sizeof label, "%.3g", hi);
    sf_image_text(img, x + w + 4, y, 2, label, ink);
    snprintf(label, sizeof label, "%.3g", lo);
    sf_image_text(img, x + w + 4, y + h - 14, 2, label, ink);
}

/* --- rasterizer -------------------------------------------------------------------------------- */
typedef struct sf__view {
    float center[3], right[3], up[3], fwd[3], eye[3];
    int persp;
    float scale;                 /* orthographic: pixels per unit; perspective: focal length in pixels */
    float cx, cy;                /* screen position of the center (orthographic) or of the axis */
    float unit_px;               /* pixels per unit at the center, for sizes in the scene */
    float to_eye[3], key_light[3], fill_light[3];   /* unit vectors of the light rig */
} sf__view;

static float sf__v3_dot(const float a[3], const float b[3]) { return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]; }

/* screen x, y (pixels, y down) and a depth key that grows toward the camera (orthographic: minus
   the depth; perspective: 1 / z, which interpolates linearly on the screen). 0 when behind. */
static int sf__view_project(const sf__view *v, const float p[3], float out[3])
{
    float d[3], x, y, z;
    if (v->persp) {
        d[0] = p[0] - v->eye[0]; d[1] = p[1] - v->eye[1]; d[2] = p[2] - v->eye[2];
        z = sf__v3_dot(d, v->fwd);
        if (!(z > 1e-6f)) return 0;
        x = sf__v3_dot(d, v->right); y = sf__v3_dot(d, v->up);
        out[0] = v->cx + v->scale * x / z;
        out[1] = v->cy - v->scale * y / z;
        out[2] = 1.0f / z;
    } else {
        d[0] = p[0] - v->center[0]; d[1] = p[1] - v->center[1]; d[2] = p[2] - v->center[2];
        out[0] = v->cx + v->scale * sf__v3_dot(d, v->right);
        out[1] = v->cy - v->scale * sf__v3_dot(d, v->up);
        out[2] = -sf__v3_dot(d, v->fwd);
    }
    return 1;
}

static void sf__view_lights(sf__view *v)
{
    int c;
    for (c = 0; c < 3; c++) {
        v->to_eye[c] = -v->fwd[c];
        v->key_light[c] = 0.8f * v->to_eye[c] + 0.5f * v->up[c] - 0.35f * v->right[c];
        v->fill_light[c] = 0.6f * v->to_eye[c] - 0.2f * v->up[c] + 0.6f * v->right[c];
    }
    sf__normalize3(v->key_light);
    sf__normalize3(v->fill_light);
}

static sf_result sf__view_setup(sf_context *ctx, const sf_render_options *o, const sf_cube *frame, int W, int H, sf__view *v)
{
    float up0[3] = {0, 0, 0}, dir[3], az, el, radius, half[3];
    int c, k;
    memset(v, 0, sizeof *v);
    for (c = 0; c < 3; c++) { v->center[c] = 0.5f * (frame->lo[c] + frame->hi[c]); half[c] = 0.5f * (frame->hi[c] - frame->lo[c]); }
    radius = sqrtf(half[0] * half[0] + half[1] * half[1] + half[2] * half[2]);
    if (!(radius > 0.0f) || !isfinite(radius)) radius = 1.0f;
    if (o->camera) {
        const sf_camera *cam = o->camera;
        float fov = cam->fov_y_degrees > 0.0f ? cam->fov_y_degrees : 45.0f;
        for (c = 0; c < 3; c++) { v->eye[c] = cam->position[c]; v->fwd[c] = cam->target[c] - cam->position[c]; up0[c] = cam->up[c]; }
        sf__normalize3(v->fwd);
        if (up0[0] == 0.0f && up0[1] == 0.0f && up0[2] == 0.0f) {
            if (fabsf(v->fwd[1]) > 0.99f) up0[2] = 1.0f; else up0[1] = 1.0f;
        }
        if (!(fov < 179.0f) || !isfinite(sf__v3_dot(v->fwd, v->fwd)) || sf__v3_dot(v->fwd, v->fwd) < 0.5f)
            return sf_error(ctx, SF_ERR_INVALID, "render: a camera needs a position, a different target and a field of view below 179 degrees");
        v->persp = 1;
        v->scale = 0.5f * (float)H / tanf(0.5f * fov * 3.14159265f / 180.0f);
    } else {
        az = o->azimuth; el = o->elevation;
        if (!o->exact_view && az == 0.0f && el == 0.0f) { az = 35.0f; el = 20.0f; }
        if (!(el >= -90.0f && el <= 90.0f) || !isfinite(az)) return sf_error(ctx, SF_ERR_RANGE, "render: elevation must be in [-90, 90] degrees");
        az *= 3.14159265f / 180.0f;
        el *= 3.14159265f / 180.0f;
        if (o->up_axis == 1) {   /* z up: azimuth 0 looks along +y */
            dir[0] = cosf(el) * sinf(az); dir[1] = -cosf(el) * cosf(az); dir[2] = sinf(el);
            up0[2] = 1.0f;
        } else {                 /* y up: azimuth 0 looks along -z */
            dir[0] = cosf(el) * sinf(az); dir[1] = sinf(el); dir[2] = cosf(el) * cosf(az);
            up0[1] = 1.0f;
        }
        for (c = 0; c < 3; c++) v->fwd[c] = -dir[c];
        if (fabsf(sf__v3_dot(v->fwd, up0)) > 0.999f) {   /* straight down or up: any other up */
            up0[0] = up0[1] = up0[2] = 0.0f;
            up0[o->up_axis == 1 ? 1 : 2] = -1.0f;
        }
        v->persp = o->perspective;
        if (v->persp) {
            float fov = o->fov_y_degrees > 0.0f ? o->fov_y_degrees : 30.0f, dist;
            if (!(fov < 179.0f)) return sf_error(ctx, SF_ERR_RANGE, "render: field of view %g is not below 179 degrees", fov);
            dist = 1.08f * radius / sinf(0.5f * fov * 3.14159265f / 180.0f * (W < H ? (float)W / H : 1.0f));
            for (c = 0; c < 3; c++) v->eye[c] = v->center[c] - dist * v->fwd[c];
            v->scale = 0.5f * (float)H / tanf(0.5f * fov * 3.14159265f / 180.0f);
        }
    }
    sf__cross3(v->fwd, up0, v->right);
    sf__normalize3(v->right);
    sf__cross3(v->right, v->fwd, v->up);
    sf__view_lights(v);
    v->cx = 0.5f * (float)W;
    v->cy = 0.5f * (float)H;
    if (!v->persp) {
        /* fit the frame's 8 corners on the screen, 6% margin */
        float xlo = 1e30f, xhi = -1e30f, ylo = 1e30f, yhi = -1e30f;
        for (k = 0; k < 8; k++) {
            float p[3], d[3], x, y;
            for (c = 0; c < 3; c++) { p[c] = (k >> c) & 1 ? frame->hi[c] : frame->lo[c]; d[c] = p[c] - v->center[c]; }
            x = sf__v3_dot(d, v->right); y = sf__v3_dot(d, v->up);
            if (x < xlo) xlo = x;
            if (x > xhi) xhi = x;
            if (y < ylo) ylo = y;
            if (y > yhi) yhi = y;
        }
        v->scale = 0.88f * fminf((float)W / fmaxf(xhi - xlo, 1e-20f), (float)H / fmaxf(yhi - ylo, 1e-20f));
        v->cx = 0.5f * (float)W - v->scale * 0.5f * (xlo + xhi);
        v->cy = 0.5f * (float)H + v->scale * 0.5f * (ylo + yhi);
        v->unit_px = v->scale;
    } else {
        float d[3];
        for (c = 0; c < 3; c++) d[c] = v->center[c] - v->eye[c];
        v->unit_px = v->scale / fmaxf(sf__v3_dot(d, v->fwd), 1e-12f);
    }
    return SF_OK;
}

/* the light rig: a key light from the upper left of the camera, a fill light, ambient, rim */
static void sf__shade(const sf__view *v, const float n_in[3], const unsigned char albedo[3], unsigned char out[3])
{
    const float *vd = v->to_eye, *l1 = v->key_light, *l2 = v->fill_light;
    float n[3], d1, d2, nv, rim, lum;
    int c;
    for (c = 0; c < 3; c++) n[c] = n_in[c];
    sf__normalize3(n);
    nv = sf__v3_dot(n, vd);
    if (nv < 0.0f) { n[0] = -n[0]; n[1] = -n[1]; n[2] = -n[2]; nv = -nv; }   /* two-sided */
    d1 = fmaxf(0.0f, sf__v3_dot(n, l1));
    d2 = fmaxf(0.0f, sf__v3_dot(n, l2));
    rim = 1.0f - nv;
    rim = 0.18f * rim * rim * rim;
    lum = 0.30f + 0.62f * d1 + 0.20f * d2;
    for (c = 0; c < 3; c++) {
        float x = (float)albedo[c] * lum + 255.0f * rim;
        out[c] = (unsigned char)(x > 255.0f ? 255.0f : x);
    }
}

typedef struct sf__raster {
    int W, H;                    /* supersampled size */
    float *key;                  /* (H, W) depth keys, -inf where empty */
    int32_t *id;                 /* (H, W) face, or n_faces + point, or -1 */
    unsigned char *rgb;          /* (H, W, 3) */
    float *scr;                  /* (V, 3) screen x, y, key; key NaN: behind the camera */
    float *nrm;                  /* (V, 3) vertex normals (smooth shading) */
} sf__raster;

/* libm's fminf / fmaxf are calls (they handle NaN); the rasterizer's values are never NaN */
static float sf__minf(float a, float b) { return a < b ? a : b; }
static float sf__maxf(float a, float b) { return a > b ? a : b; }

static void sf__raster_triangles(sf__raster *R, const sf_mesh *m)
{
    int f;
    for (f = 0; f < m->n_faces; f++) {
        const int32_t *t = m->faces + 3 * (size_t)f;
        const float *a = R->scr + 3 * (size_t)t[0], *b = R->scr + 3 * (size_t)t[1], *c = R->scr + 3 * (size_t)t[2];
        float area, x0, x1, y0, y1, A0, B0, A1, B1, A2, B2, inv;
        int ix0, ix1, iy0, iy1, x, y;
        if (!(a[2] == a[2]) || !(b[2] == b[2]) || !(c[2] == c[2])) continue;
        area = (b[0] - a[0]) * (c[1] - a[1]) - (c[0] - a[0]) * (b[1] - a[1]);
        if (area < 0.0f) { const float *s = b; b = c; c = s; area = -area; }
        if (!(area > 1e-12f)) continue;
        x0 = sf__minf(a[0], sf__minf(b[0], c[0])); x1 = sf__maxf(a[0], sf__maxf(b[0], c[0]));
        y0 = sf__minf(a[1], sf__minf(b[1], c[1])); y1 = sf__maxf(a[1], sf__maxf(b[1], c[1]));
        ix0 = (int)sf__maxf(0.0f, ceilf(x0 - 0.5f)); ix1 = (int)sf__minf((float)R->W - 1, floorf(x1 - 0.5f));
        iy0 = (int)sf__maxf(0.0f, ceilf(y0 - 0.5f)); iy1 = (int)sf__minf((float)R->H - 1, floorf(y1 - 0.5f));
        if (ix0 > ix1 || iy0 > iy1) continue;
        /* edge functions, each the (doubled) area of the sub-triangle opposite a vertex */
        A0 = b[1] - c[1]; B0 = c[0] - b[0];
        A1 = c[1] - a[1]; B1 = a[0] - c[0];
        A2 = a[1] - b[1]; B2 = b[0] - a[0];
        inv = 1.0f / area;
        for (y = iy0; y <= iy1; y++) {
            float py = (float)y + 0.5f, px = (float)ix0 + 0.5f;
            float w0 = A0 * (px - b[0]) + B0 * (py - b[1]), w1 = A1 * (px - c[0]) + B1 * (py - c[1]), w2 = A2 * (px - a[0]) + B2 * (py - a[1]);
            size_t row = (size_t)y * R->W;
            for (x = ix0; x <= ix1; x++, w0 += A0, w1 += A1, w2 += A2) {
                if (w0 >= 0.0f && w1 >= 0.0f && w2 >= 0.0f) {
                    float k = (w0 * a[2] + w1 * b[2] + w2 * c[2]) * inv;
                    if (k > R->key[row + x]) { R->key[row + x] = k; R->id[row + x] = f; }
                }
            }
        }
    }
}

static void sf__raster_points(sf__raster *R, const sf_mesh *m, const sf__view *v, float rad_px)
{
    int i, x, y;
    float r_world = rad_px / sf__maxf(v->unit_px, 1e-20f);
    for (i = 0; i < m->n_vertices; i++) {
        const float *s = R->scr + 3 * (size_t)i;
        int x0, x1, y0, y1;
        if (!(s[2] == s[2])) continue;
        x0 = (int)sf__maxf(0.0f, floorf(s[0] - rad_px)); x1 = (int)sf__minf((float)R->W - 1, ceilf(s[0] + rad_px));
        y0 = (int)sf__maxf(0.0f, floorf(s[1] - rad_px)); y1 = (int)sf__minf((float)R->H - 1, ceilf(s[1] + rad_px));
        for (y = y0; y <= y1; y++)
            for (x = x0; x <= x1; x++) {
                float dx = ((float)x + 0.5f - s[0]) / rad_px, dy = ((float)y + 0.5f - s[1]) / rad_px, q = dx * dx + dy * dy, k;
                size_t at = (size_t)y * R->W + x;
                if (q > 1.0f) continue;
                /* the splat is a small sphere: its front bulges toward the camera */
                k = v->persp ? 1.0f / sf__maxf(1.0f / s[2] - sqrtf(1.0f - q) * r_world, 1e-12f) : s[2] + sqrtf(1.0f - q) * r_world;
                if (k > R->key[at]) { R->key[at] = k; R->id[at] = m->n_faces + i; }
            }
    }
}

/* The color of surface `id` seen at screen position (fx, fy). */
static void sf__shade_at(const sf__raster *R, const sf_mesh *m, const sf__view *v, const sf_render_options *o,
                         const unsigned char albedo[3], float rad_px, int points, int32_t id, float fx, float fy,
                         unsigned char px[3])
{
    unsigned char col[3];
    float n[3];
    int c;
    if (points && id >= m->n_faces) {
        int i = id - m->n_faces;
        const float *s = R->scr + 3 * (size_t)i;
        float dx = (fx - s[0]) / rad_px, dy = (fy - s[1]) / rad_px, q = 1.0f - dx * dx - dy * dy, dz = q > 0.0f ? sqrtf(q) : 0.0f;
        for (c = 0; c < 3; c++) {
            n[c] = dx * v->right[c] - dy * v->up[c] - dz * v->fwd[c];
            col[c] = m->colors ? m->colors[4 * (size_t)i + c] : albedo[c];
        }
    } else {
        const int32_t *t = m->faces + 3 * (size_t)id;
        const float *a = R->scr + 3 * (size_t)t[0], *b = R->scr + 3 * (size_t)t[1], *cc = R->scr + 3 * (size_t)t[2];
        float w[3], sum;
        w[0] = (b[1] - cc[1]) * (fx - cc[0]) + (cc[0] - b[0]) * (fy - cc[1]);
        w[1] = (cc[1] - a[1]) * (fx - cc[0]) + (a[0] - cc[0]) * (fy - cc[1]);
        sum = (b[0] - a[0]) * (cc[1] - a[1]) - (cc[0] - a[0]) * (b[1] - a[1]);
        w[0] /= sum; w[1] /= sum; w[2] = 1.0f - w[0] - w[1];
        if (v->persp) {   /* perspective-correct weights: screen weights times 1 / z, normalized */
            w[0] *= a[2]; w[1] *= b[2]; w[2] *= cc[2];
            sum = w[0] + w[1] + w[2];
            if (sum != 0.0f) { w[0] /= sum; w[1] /= sum; w[2] /= sum; }
        }
        if (o->shading == SF_SHADE_FLAT || !R->nrm) {
            const float *p0 = m->positions + 3 * (size_t)t[0], *p1 = m->positions + 3 * (size_t)t[1], *p2 = m->positions + 3 * (size_t)t[2];
            float e1[3], e2[3];
            for (c = 0; c < 3; c++) { e1[c] = p1[c] - p0[c]; e2[c] = p2[c] - p0[c]; }
            sf__cross3(e1, e2, n);
        } else {
            for (c = 0; c < 3; c++)
                n[c] = w[0] * R->nrm[3 * (size_t)t[0] + c] + w[1] * R->nrm[3 * (size_t)t[1] + c] + w[2] * R->nrm[3 * (size_t)t[2] + c];
        }
        for (c = 0; c < 3; c++) {
            if (m->colors) {
                float q = w[0] * m->colors[4 * (size_t)t[0] + c] + w[1] * m->colors[4 * (size_t)t[1] + c] + w[2] * m->colors[4 * (size_t)t[2] + c];
                col[c] = (unsigned char)(q < 0.0f ? 0.0f : q > 255.0f ? 255.0f : q + 0.5f);
            } else col[c] = albedo[c];
        }
    }
    sf__shade(v, n, col, px);
}

/* Shades the samples. A block of ss x ss samples (one output pixel) that one surface covers
   wholly is shaded once, at the block's center (inside that surface, which is convex), and the
   color given to all of its samples: only the edges pay for every sample. */
static void sf__raster_shade(sf__raster *R, const sf_mesh *m, const sf__view *v, const sf_render_options *o,
                             const unsigned char albedo[3], const unsigned char bg[3], float rad_px, int points, int ss)
{
    int bx, by, x, y;
    for (by = 0; by < R->H / ss; by++)
        for (bx = 0; bx < R->W / ss; bx++) {
            size_t first = (size_t)(by * ss) * R->W + (size_t)bx * ss;
            int32_t id = R->id[first];
            int same = 1;
            for (y = 0; y < ss && same; y++)
                for (x = 0; x < ss; x++)
                    if (R->id[first + (size_t)y * R->W + x] != id) { same = 0; break; }
            if (same) {
                unsigned char col[3];
                if (id < 0) { col[0] = bg[0]; col[1] = bg[1]; col[2] = bg[2]; }
                else sf__shade_at(R, m, v, o, albedo, rad_px, points, id, (float)((bx + 0.5) * ss), (float)((by + 0.5) * ss), col);
                for (y = 0; y < ss; y++)
                    for (x = 0; x < ss; x++) {
                        unsigned char *px = R->rgb + 3 * (first + (size_t)y * R->W + x);
                        px[0] = col[0]; px[1] = col[1]; px[2] = col[2];
                    }
                continue;
            }
            for (y = 0; y < ss; y++)
                for (x = 0; x < ss; x++) {
                    size_t at = first + (size_t)y * R->W + x;
                    unsigned char *px = R->rgb + 3 * at;
                    int32_t sid = R->id[at];
                    if (sid < 0) { px[0] = bg[0]; px[1] = bg[1]; px[2] = bg[2]; }
                    else sf__shade_at(R, m, v, o, albedo, rad_px, points, sid, (float)(bx * ss + x) + 0.5f, (float)(by * ss + y) + 0.5f, px);
                }
        }
}

/* a 3-D segment, depth-tested: full strength where in front of the surface, faint behind it */
static void sf__raster_segment(sf__raster *R, const sf__view *v, const float p0[3], const float p1[3], const unsigned char rgb[3],
                               int width)
{
    float a[3], b[3];
    int steps, s, dx, dy;
    if (!sf__view_project(v, p0, a) || !sf__view_project(v, p1, b)) return;
    steps = (int)ceilf(fmaxf(fabsf(b[0] - a[0]), fabsf(b[1] - a[1])));
    if (steps < 1) steps = 1;
    if (steps > 4 * (R->W + R->H)) return;      /* far off screen */
    for (s = 0; s <= steps; s++) {
        float t = (float)s / (float)steps, x = a[0] + t * (b[0] - a[0]), y = a[1] + t * (b[1] - a[1]), k = a[2] + t * (b[2] - a[2]);
        for (dy = 0; dy < width; dy++)
            for (dx = 0; dx < width; dx++) {
                int ix = (int)floorf(x) + dx - width / 2, iy = (int)floorf(y) + dy - width / 2, c;
                size_t at;
                float alpha;
                if (ix < 0 || iy < 0 || ix >= R->W || iy >= R->H) continue;
                at = (size_t)iy * R->W + ix;
                alpha = k >= R->key[at] - 1e-4f * fabsf(k) ? 0.85f : 0.2f;
                for (c = 0; c < 3; c++) R->rgb[3 * at + c] = (unsigned char)(alpha * rgb[c] + (1.0f - alpha) * R->rgb[3 * at + c] + 0.5f);
            }
    }
}

static void sf__raster_overlays(sf__raster *R, const sf__view *v, const sf_render_options *o, const sf_cube *frame, int ss)
{
    static const unsigned char grid_rgb[3] = {150, 155, 165}, edge_rgb[3] = {90, 95, 105};
    int a, k, e;
    if (o->grid_res > 0) {
        int res = o->grid_res > 256 ? 256 : o->grid_res;
        float vd[3];
        for (a = 0; a < 3; a++) vd[a] = -v->fwd[a];
        /* on each axis the face away from the camera carries the grid: lines at the voxel boundaries */
        for (a = 0; a < 3; a++) {
            int b = (a + 1) % 3, c = (a + 2) % 3, dir;
            float at = vd[a] > 0.0f ? frame->lo[a] : frame->hi[a];
            for (dir = 0; dir < 2; dir++) {
                int u = dir ? b : c, w = dir ? c : b;
                for (k = 0; k <= res; k++) {
                    float p0[3], p1[3];
                    p0[a] = p1[a] = at;
                    p0[u] = p1[u] = frame->lo[u] + (frame->hi[u] - frame->lo[u]) * (float)k / (float)res;
                    p0[w] = frame->lo[w];
                    p1[w] = frame->hi[w];
                    sf__raster_segment(R, v, p0, p1, grid_rgb, ss);
                }
            }
        }
        for (e = 0; e < 12; e++) {     /* the cube's outline */
            int axis = e / 4, o1 = (axis + 1) % 3, o2 = (axis + 2) % 3;
            float p0[3], p1[3];
            p0[o1] = p1[o1] = e & 1 ? frame->hi[o1] : frame->lo[o1];
            p0[o2] = p1[o2] = e & 2 ? frame->hi[o2] : frame->lo[o2];
            p0[axis] = frame->lo[axis];
            p1[axis] = frame->hi[axis];
            sf__raster_segment(R, v, p0, p1, edge_rgb, ss);
        }
    }
    if (o->flow && o->flow->v && o->flow->res > 0) {
        const sf_flow_field *f = o->flow;
        int r = f->res, i, j, q, stride = (f->res + 7) / 8, off = stride / 2;
        float h[3], vmax = 0.0f;
        size_t n = (size_t)r * r * r, idx;
        for (idx = 0; idx < n; idx++) {
            const float *d = f->v + 3 * idx;
            float l = sqrtf(d[0] * d[0] + d[1] * d[1] + d[2] * d[2]);
            if (l > vmax) vmax = l;
        }
        for (a = 0; a < 3; a++) h[a] = (f->cube.hi[a] - f->cube.lo[a]) / (float)r;
        /* at most 8 arrows an axis (every stride-th vertex), so the shape stays in sight */
        for (i = off; vmax > 0.0f && i < r; i += stride)
            for (j = off; j < r; j += stride)
                for (q = off; q < r; q += stride) {
                    const float *d = f->v + 3 * (((size_t)i * r + j) * r + q);
                    float l = sqrtf(d[0] * d[0] + d[1] * d[1] + d[2] * d[2]), p0[3], p1[3];
                    unsigned char rgb[3];
                    if (l < 0.02f * vmax) continue;       /* the quiet part of the lattice stays clear */
                    p0[0] = f->cube.lo[0] + ((float)i + 0.5f) * h[0];
                    p0[1] = f->cube.lo[1] + ((float)j + 0.5f) * h[1];
                    p0[2] = f->cube.lo[2] + ((float)q + 0.5f) * h[2];
                    for (a = 0; a < 3; a++) p1[a] = p0[a] + d[a];
                    sf_colormap_viridis(l / vmax, rgb);
                    sf__raster_segment(R, v, p0, p1, rgb, ss);
                }
    }
}

static sf_result sf__render_panel(sf_context *ctx, const sf_mesh *m, const sf_render_options *o, const sf_cube *frame,
                                  sf_image *out, int x_off)
{
    int W = o->width > 0 ? o->width : 800, H = o->height > 0 ? o->height : 600;
    int ss = o->supersample > 0 ? o->supersample : 2, points, x, y, c, i;
    size_t N, V = (size_t)m->n_vertices, need;
    sf__raster R;
    sf__view v;
    unsigned char albedo[3], bg[3];
    float rad_px, *base;
    sf_result r;
    if (ss > 4) ss = 4;
    R.W = W * ss;
    R.H = H * ss;
    if ((r = sf__view_setup(ctx, o, frame, R.W, R.H, &v)) != SF_OK) return r;
    points = o->point_cloud || m->n_faces == 0;
    N = (size_t)R.W * R.H;
    need = 2 * N + (3 * N + 3) / 4 + 6 * V + 16;     /* floats: key, id, rgb, screen, normals */
    base = sf__scratch(ctx, need);
    if (!base) return SF_ERR_NOMEM;
    R.key = base;
    R.id = (int32_t *)(base + N);
    R.rgb = (unsigned char *)(base + 2 * N);
    R.scr = base + 2 * N + (3 * N + 3) / 4;
    R.nrm = NULL;
    for (i = 0; i < (int)N; i++) { R.key[i] = -INFINITY; R.id[i] = -1; }
    for (i = 0; i < m->n_vertices; i++)
        if (!sf__view_project(&v, m->positions + 3 * (size_t)i, R.scr + 3 * (size_t)i)) R.scr[3 * (size_t)i + 2] = NAN;
    for (c = 0; c < 3; c++) {
        albedo[c] = o->color[0] || o->color[1] || o->color[2] ? o->color[c] : (unsigned char)(c == 0 ? 178 : c == 1 ? 188 : 206);
        bg[c] = o->black_background || o->background[0] || o->background[1] || o->background[2] ? o->background[c] : 255;
    }
    if (!points && o->shading == SF_SHADE_SMOOTH) {
        R.nrm = R.scr + 3 * V;
        if (m->normals) memcpy(R.nrm, m->normals, 3 * V * sizeof(float));
        else {   /* area-weighted vertex normals of this mesh, without touching it */
            int f;
            memset(R.nrm, 0, 3 * V * sizeof(float));
            for (f = 0; f < m->n_faces; f++) {
                const int32_t *t = m->faces + 3 * (size_t)f;
                const float *p0 = m->positions + 3 * (size_t)t[0], *p1 = m->positions + 3 * (size_t)t[1], *p2 = m->positions + 3 * (size_t)t[2];
                float e1[3], e2[3], n[3];
                int k;
                for (c = 0; c < 3; c++) { e1[c] = p1[c] - p0[c]; e2[c] = p2[c] - p0[c]; }
                sf__cross3(e1, e2, n);
                for (k = 0; k < 3; k++)
                    for (c = 0; c < 3; c++) R.nrm[3 * (size_t)t[k] + c] += n[c];
            }
        }
    }
    rad_px = (o->point_radius > 0.0f ? o->point_radius : fmaxf(1.2f, 0.004f * (float)(W < H ? W : H))) * (float)ss;
    if (points) sf__raster_points(&R, m, &v, rad_px);
    else sf__raster_triangles(&R, m);
    sf__raster_shade(&R, m, &v, o, albedo, bg, rad_px, points, ss);
    sf__raster_overlays(&R, &v, o, frame, ss);
    /* box filter down to the output */
    for (y = 0; y < H; y++)
        for (x = 0; x < W; x++) {
            unsigned sum[3] = {0, 0, 0};
            unsigned char rgb[3];
            int a, b;
            for (a = 0; a < ss; a++) {
                const unsigned char *row = R.rgb + 3 * ((size_t)(y * ss + a) * R.W + (size_t)x * ss);
                for (b = 0; b < ss; b++) { sum[0] += row[3 * b]; sum[1] += row[3 * b + 1]; sum[2] += row[3 * b + 2]; }
            }
            for (c = 0; c < 3; c++) rgb[c] = (unsigned char)((sum[c] + (unsigned)(ss * ss) / 2) / (unsigned)(ss * ss));
            sf__image_set(out, x_off + x, y, rgb);
        }
    return SF_OK;
}

static sf_result sf__render_check(sf_context *ctx, const sf_mesh *m, int k)
{
    size_t i;
    if (!m || m->n_vertices <= 0 || !m->positions) return sf_error(ctx, SF_ERR_INVALID, "render: shape %d is empty", k);
    for (i = 0; i < 3 * (size_t)m->n_vertices; i++)
        if (!isfinite(m->positions[i])) return sf_error(ctx, SF_ERR_INVALID, "render: shape %d has a NaN or infinite coordinate (vertex %lu)", k, (unsigned long)(i / 3));
    for (i = 0; i < 3 * (size_t)m->n_faces; i++)
        if (!m->faces || m->faces[i] < 0 || m->faces[i] >= m->n_vertices) return sf_error(ctx, SF_ERR_RANGE, "render: shape %d has a face index out of range (face %lu)", k, (unsigned long)(i / 3));
    return SF_OK;
}

SFDEF sf_result sf_render_panels(sf_context *ctx, const sf_mesh *const *meshes, int n, const sf_render_options *opts,
                                 sf_image *out)
{
    sf_render_options o;
    sf_cube frame;
    int k, c, W, H;
    sf_result r;
    memset(out, 0, sizeof *out);
    if (opts) o = *opts; else memset(&o, 0, sizeof o);
    W = o.width > 0 ? o.width : 800;
    H = o.height > 0 ? o.height : 600;
    if (n < 1 || !meshes) return sf_error(ctx, SF_ERR_INVALID, "render: no shapes");
    if (W > SF_IMAGE_MAX_SIDE || H > SF_IMAGE_MAX_SIDE || (size_t)W * n > SF_IMAGE_MAX_SIDE || o.width < 0 || o.height < 0)
        return sf_error(ctx, SF_ERR_RANGE, "render: size %d x %d (x %d panels) is outside 1 .. %d", W, H, n, SF_IMAGE_MAX_SIDE);
    if (o.supersample < 0 || o.point_radius < 0.0f || o.grid_res < 0) return sf_error(ctx, SF_ERR_INVALID, "render: negative supersample, point radius or grid");
    for (k = 0; k < n; k++)
        if ((r = sf__render_check(ctx, meshes[k], k)) != SF_OK) return r;
    if (o.frame) frame = *o.frame;
    else {
        for (k = 0; k < n; k++) {
            float lo[3], hi[3];
            sf_mesh_bounds(meshes[k], lo, hi);
            for (c = 0; c < 3; c++) {
                if (k == 0 || lo[c] < frame.lo[c]) frame.lo[c] = lo[c];
                if (k == 0 || hi[c] > frame.hi[c]) frame.hi[c] = hi[c];
            }
        }
    }
    for (c = 0; c < 3; c++)
        if (!(frame.hi[c] >= frame.lo[c]) || !isfinite(frame.lo[c]) || !isfinite(frame.hi[c]))
            return sf_error(ctx, SF_ERR_INVALID, "render: the frame cube is not finite or has hi < lo");
    if (frame.hi[0] == frame.lo[0] && frame.hi[1] == frame.lo[1] && frame.hi[2] == frame.lo[2])
        for (c = 0; c < 3; c++) { frame.lo[c] -= 0.5f; frame.hi[c] += 0.5f; }   /* a single point: a unit frame */
    if ((r = sf_image_alloc(ctx, out, W * n, H, 3)) != SF_OK) return r;
    for (k = 0; k < n; k++)
        if ((r = sf__render_panel(ctx, meshes[k], &o, &frame, out, k * W)) != SF_OK) { sf_image_free(out); return r; }
    return SF_OK;
}

SFDEF sf_result sf_render(sf_context *ctx, const sf_mesh *m, const sf_render_options *opts, sf_image *out)
{
    const sf_mesh *one[1];
    one[0] = m;
    return sf_render_panels(ctx, one, 1, opts, out);
}

/* --- SVG plots --------------------------------------------------------------------------------- */
typedef struct sf__svg { sf_context *ctx; sf_write_fn fn; void *user; int failed; } sf__svg;
static void sf__svg_out(sf__svg *s, const char *fmt, ...)
#if defined(__GNUC__) || defined(__clang__)
    __attribute__((format(printf, 2, 3)))
#endif
    ;
static void sf__svg_out(sf__svg *s, const char *fmt, ...)
{
    char buf[512];
    va_list ap;
    int n;
    if (s->failed) return;
    va_start(ap, fmt);
    n = vsnprintf(buf, sizeof buf, fmt, ap);
    va_end(ap);
    if (n < 0) { s->failed = 1; return; }
    if ((size_t)n >= sizeof buf) n = (int)sizeof buf - 1;
    if (s->fn(s->user, buf, (size_t)n)) s->failed = 1;
}
/* text content with &, <, >, " escaped (and control characters dropped) */
static void sf__svg_text(sf__svg *s, const char *t)
{
    char buf[256];
    size_t n = 0;
    for (; t && *t; t++) {
        const char *rep = *t == '&' ? "&amp;" : *t == '<' ? "&lt;" : *t == '>' ? "&gt;" : *t == '"' ? "&quot;" : NULL;
        if (n + 8 > sizeof buf) { if (s->fn(s->user, buf, n)) s->failed = 1; n = 0; }
        if (rep) { memcpy(buf + n, rep, strlen(rep)); n += strlen(rep); }
        else if ((unsigned char)*t >= 0x20) buf[n++] = *t;
    }
    if (n && !s->failed && s->fn(s->user, buf, n)) s->failed = 1;
}

static double sf__nice_step(double range, int target)
{
    double raw = range / (target > 0 ? target : 5), p = pow(10.0, floor(log10(raw))), f = raw / p;
    return (f < 1.5 ? 1.0 : f < 3.0 ? 2.0 : f < 7.0 ? 5.0 : 10.0) * p;
}

typedef struct sf__axis { double lo, hi; int log; float px0, px1; } sf__axis;
static float sf__axis_map(const sf__axis *a, double v)
{
    double t = a->log ? (log10(v) - log10(a->lo)) / (log10(a->hi) - log10(a->lo)) : (v - a->lo) / (a->hi - a->lo);
    return (float)(a->px0 + t * (a->px1 - a->px0));
}
static int sf__axis_ok(const sf__axis *a, double v) { return isfinite(v) && (!a->log || v > 0.0); }

/* range of the finite (and, on a log axis, positive) values; pads a linear axis by 4% */
static int sf__axis_fit(sf__axis *a, double lo, double hi, int any)
{
    if (!any) return 0;
    if (a->log) {
        double l = floor(log10(lo)), h = ceil(log10(hi));
        if (h <= l) h = l + 1;
        a->lo = pow(10.0, l);
        a->hi = pow(10.0, h);
    } else {
        double pad = (hi - lo) * 0.04;
        if (hi == lo) pad = lo != 0.0 ? fabs(lo) * 0.1 : 1.0;
        a->lo = lo - pad;
        a->hi = hi + pad;
    }
    return 1;
}

static void sf__svg_ticks(sf__svg *s, const sf__axis *a, int vertical, float other0, float other1)
{
    double t, step;
    char label[32];
    if (a->log) {
        double d;
        for (d = log10(a->lo); d <= log10(a->hi) + 1e-9; d += 1.0) {
            float p = sf__axis_map(a, pow(10.0, d));
            snprintf(label, sizeof label, "%g", pow(10.0, d));
            if (vertical) {
                sf__svg_out(s, "<line x1=\"%.1f\" y1=\"%.1f\" x2=\"%.1f\" y2=\"%.1f\" stroke=\"#e3e3e3\"/>\n", other0, p, other1, p);
                sf__svg_out(s, "<text x=\"%.1f\" y=\"%.1f\" text-anchor=\"end\" font-size=\"11\">%s</text>\n", other0 - 6, p + 4, label);
            } else {
                sf__svg_out(s, "<line x1=\"%.1f\" y1=\"%.1f\" x2=\"%.1f\" y2=\"%.1f\" stroke=\"#e3e3e3\"/>\n", p, other0, p, other1);
                sf__svg_out(s, "<text x=\"%.1f\" y=\"%.1f\" text-anchor=\"middle\" font-size=\"11\">%s</text>\n", p, other0 + 16, label);
            }
        }
        return;
    }
    step = sf__nice_step(a->hi - a->lo, vertical ? 6 : 7);
    for (t = ceil(a->lo / step) * step; t <= a->hi + step * 1e-9; t += step) {
        float p = sf__axis_map(a, t);
        double show = fabs(t) < step * 1e-9 ? 0.0 : t;
        snprintf(label, sizeof label, "%g", show);
        if (vertical) {
            sf__svg_out(s, "<line x1=\"%.1f\" y1=\"%.1f\" x2=\"%.1f\" y2=\"%.1f\" stroke=\"#e3e3e3\"/>\n", other0, p, other1, p);
            sf__svg_out(s, "<text x=\"%.1f\" y=\"%.1f\" text-anchor=\"end\" font-size=\"11\">%s</text>\n", other0 - 6, p + 4, label);
        } else {
            sf__svg_out(s, "<line x1=\"%.1f\" y1=\"%.1f\" x2=\"%.1f\" y2=\"%.1f\" stroke=\"#e3e3e3\"/>\n", p, other0, p, other1);
            sf__svg_out(s, "<text x=\"%.1f\" y=\"%.1f\" text-anchor=\"middle\" font-size=\"11\">%s</text>\n", p, other0 + 16, label);
        }
    }
}

SFDEF sf_result sf_svg_plot_to_func(sf_context *ctx, const sf_plot *p, sf_write_fn fn, void *user)
{
    static const char palette[8][8] = {"#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f"};
    sf__svg s;
    sf__axis ax, ay;
    int W, H, k, i, bars, any_x = 0, any_y = 0, n_legend;
    double xlo = 0, xhi = 0, ylo = 0, yhi = 0;
    float left = 72, right, top = 36, bottom;
    if (!p || !fn) return sf_error(ctx, SF_ERR_INVALID, "plot: no plot or no writer");
    W = p->width > 0 ? p->width : 640;
    H = p->height > 0 ? p->height : 420;
    if (p->width < 0 || p->height < 0 || W > SF_IMAGE_MAX_SIDE || H > SF_IMAGE_MAX_SIDE || W < 160 || H < 120)
        return sf_error(ctx, SF_ERR_RANGE, "plot: size %d x %d is outside 160 x 120 .. %d", W, H, SF_IMAGE_MAX_SIDE);
    bars = p->n_groups > 0;
    memset(&ax, 0, sizeof ax);
    memset(&ay, 0, sizeof ay);
    ax.log = p->logx && !bars;
    ay.log = p->logy;
    if (bars) {
        if (p->n_categories < 1 || !p->values || !p->categories || !p->groups)
            return sf_error(ctx, SF_ERR_INVALID, "plot: a bar chart needs categories, groups and values");
        for (i = 0; i < p->n_categories * p->n_groups; i++)
            if (sf__axis_ok(&ay, p->values[i])) {
                if (!any_y || p->values[i] < ylo) ylo = p->values[i];
                if (!any_y || p->values[i] > yhi) yhi = p->values[i];
                any_y = 1;
            }
        if (!ay.log && any_y) { if (ylo > 0) ylo = 0; if (yhi < 0) yhi = 0; }
        n_legend = p->n_groups;
    } else {
        if (p->n_series < 1 || !p->series) return sf_error(ctx, SF_ERR_INVALID, "plot: no series");
        for (k = 0; k < p->n_series; k++) {
            const sf_plot_series *se = &p->series[k];
            if (se->n < 0 || (se->n > 0 && !se->y)) return sf_error(ctx, SF_ERR_INVALID, "plot: series %d has no values", k);
            for (i = 0; i < se->n; i++) {
                double x = se->x ? se->x[i] : (double)i, y = se->y[i];
                if (!sf__axis_ok(&ax, x) || !sf__axis_ok(&ay, y)) continue;
                if (!any_x || x < xlo) xlo = x;
                if (!any_x || x > xhi) xhi = x;
                if (!any_y || y < ylo) ylo = y;
                if (!any_y || y > yhi) yhi = y;
                any_x = any_y = 1;
            }
        }
        n_legend = p->n_series;
    }
    if (p->fixed_y) {
        if (!(p->ymax > p->ymin) || (ay.log && !(p->ymin > 0.0))) return sf_error(ctx, SF_ERR_INVALID, "plot: bad fixed y range [%g, %g]", p->ymin, p->ymax);
        ylo = p->ymin; yhi = p->ymax; any_y = 1;
    }
    if (!sf__axis_fit(&ay, ylo, yhi, any_y) || (!bars && !sf__axis_fit(&ax, xlo, xhi, any_x)))
        return sf_error(ctx, SF_ERR_INVALID, "plot: no finite%s values to plot", ay.log || ax.log ? " (and positive, on a log axis)" : "");
    if (p->fixed_y && !ay.log) { ay.lo = p->ymin; ay.hi = p->ymax; }
    right = (float)W - 20;
    bottom = (float)H - (bars ? 64 : 50);
    ax.px0 = left; ax.px1 = right;
    ay.px0 = bottom; ay.px1 = top;
    s.ctx = ctx; s.fn = fn; s.user = user; s.failed = 0;
    sf__svg_out(&s, "<?xml version=\"1.0\" encoding=\"UTF-8\"?>\n<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"%d\" height=\"%d\" "
                    "viewBox=\"0 0 %d %d\" font-family=\"Helvetica, Arial, sans-serif\">\n", W, H, W, H);
    sf__svg_out(&s, "<rect width=\"100%%\" height=\"100%%\" fill=\"white\"/>\n");
    if (p->title) { sf__svg_out(&s, "<text x=\"%.1f\" y=\"22\" text-anchor=\"middle\" font-size=\"15\">", 0.5f * (left + right)); sf__svg_text(&s, p->title); sf__svg_out(&s, "</text>\n"); }
    sf__svg_ticks(&s, &ay, 1, left, right);
    if (!bars) sf__svg_ticks(&s, &ax, 0, bottom, top);
    sf__svg_out(&s, "<rect x=\"%.1f\" y=\"%.1f\" width=\"%.1f\" height=\"%.1f\" fill=\"none\" stroke=\"#333\"/>\n", left, top, right - left, bottom - top);
    if (p->xlabel) { sf__svg_out(&s, "<text x=\"%.1f\" y=\"%d\" text-anchor=\"middle\" font-size=\"12\">", 0.5f * (left + right), H - 10); sf__svg_text(&s, p->xlabel); sf__svg_out(&s, "</text>\n"); }
    if (p->ylabel) {
        sf__svg_out(&s, "<text x=\"16\" y=\"%.1f\" text-anchor=\"middle\" font-size=\"12\" transform=\"rotate(-90 16 %.1f)\">", 0.5f * (top + bottom), 0.5f * (top + bottom));
        sf__svg_text(&s, p->ylabel);
        sf__svg_out(&s, "</text>\n");
    }
    if (bars) {
        float slot = (right - left) / (float)p->n_categories, bw = 0.8f * slot / (float)p->n_groups;
        double base = ay.log ? ay.lo : (ay.lo > 0 ? ay.lo : ay.hi < 0 ? ay.hi : 0.0);
        float y0 = sf__axis_map(&ay, base);
        for (i = 0; i < p->n_categories; i++) {
            float cx = left + slot * ((float)i + 0.5f);
            for (k = 0; k < p->n_groups; k++) {
                double v = p->values[(size_t)i * p->n_groups + k];
                float x = left + slot * (float)i + 0.1f * slot + bw * (float)k, y1;
                if (!sf__axis_ok(&ay, v)) continue;
                if (v > ay.hi) v = ay.hi;
                if (v < ay.lo) v = ay.lo;
                y1 = sf__axis_map(&ay, v);
                sf__svg_out(&s, "<rect x=\"%.1f\" y=\"%.1f\" width=\"%.1f\" height=\"%.1f\" fill=\"%s\"><title>%g</title></rect>\n",
                            x, y1 < y0 ? y1 : y0, bw * 0.92f, fabsf(y0 - y1), palette[k % 8], p->values[(size_t)i * p->n_groups + k]);
            }
            sf__svg_out(&s, "<text x=\"%.1f\" y=\"%.1f\" text-anchor=\"end\" font-size=\"11\" transform=\"rotate(-30 %.1f %.1f)\">", cx, bottom + 14, cx, bottom + 14);
            sf__svg_text(&s, p->categories[i]);
            sf__svg_out(&s, "</text>\n");
        }
    } else {
        for (k = 0; k < p->n_series; k++) {
            const sf_plot_series *se = &p->series[k];
            int open = 0;
            for (i = 0; i < se->n; i++) {
                double x = se->x ? se->x[i] : (double)i, y = se->y[i];
                if (!sf__axis_ok(&ax, x) || !sf__axis_ok(&ay, y)) {   /* a gap */
                    if (open) sf__svg_out(&s, "\"/>\n");
                    open = 0;
                    continue;
                }
                if (!open) sf__svg_out(&s, "<polyline fill=\"none\" stroke=\"%s\" stroke-width=\"1.8\"%s points=\"", palette[k % 8],
                                       se->dashed ? " stroke-dasharray=\"6 4\"" : "");
                sf__svg_out(&s, "%.2f,%.2f ", sf__axis_map(&ax, x), sf__axis_map(&ay, y));
                open = 1;
            }
            if (open) sf__svg_out(&s, "\"/>\n");
        }
    }
    /* the legend, top right inside the plot, on a white box so that lines under it stay apart */
    if (n_legend > 0)
        sf__svg_out(&s, "<rect x=\"%.1f\" y=\"%.1f\" width=\"146\" height=\"%.1f\" fill=\"white\" fill-opacity=\"0.85\" stroke=\"#cccccc\"/>\n",
                    right - 156, top + 4, 16.0f * (float)n_legend + 6);
    for (k = 0; k < n_legend; k++) {
        const char *name = bars ? p->groups[k] : p->series[k].name;
        float y = top + 16 + 16 * (float)k, x = right - 150;
        if (!name) continue;
        if (bars) sf__svg_out(&s, "<rect x=\"%.1f\" y=\"%.1f\" width=\"18\" height=\"9\" fill=\"%s\"/>\n", x, y - 8, palette[k % 8]);
        else sf__svg_out(&s, "<line x1=\"%.1f\" y1=\"%.1f\" x2=\"%.1f\" y2=\"%.1f\" stroke=\"%s\" stroke-width=\"2\"%s/>\n", x, y - 4, x + 18, y - 4,
                         palette[k % 8], p->series[k].dashed ? " stroke-dasharray=\"6 4\"" : "");
        sf__svg_out(&s, "<text x=\"%.1f\" y=\"%.1f\" font-size=\"11\">", x + 24, y);
        sf__svg_text(&s, name);
        sf__svg_out(&s, "</text>\n");
    }
    sf__svg_out(&s, "</svg>\n");
    if (s.failed) return sf_error(ctx, SF_ERR_IO, "plot: write failed");
    return SF_OK;
}

#ifndef SF_NO_STDIO
static sf_result sf__produce_svg(sf_context *ctx, sf_write_fn fn, void *fn_user, void *user)
{
    return sf_svg_plot_to_func(ctx, (const sf_plot *)user, fn, fn_user);
}
SFDEF sf_result sf_svg_plot(sf_context *ctx, const char *path, const sf_plot *plot)
{
    sf_result r;
    if (!plot) return sf_error(ctx, SF_ERR_INVALID, "%s: no plot", path);
    r = sf_write_file_atomic(ctx, path, sf__produce_svg, (void *)(uintptr_t)plot);
    return r;
}
#endif

#endif /* SF_NO_PICTURES */

#endif /* SHAPEFLOW_IMPLEMENTATION_DONE */
#endif /* SHAPEFLOW_IMPLEMENTATION */
