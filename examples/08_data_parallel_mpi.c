/* 08_data_parallel_mpi: data-parallel training over MPI. Each process (rank) trains a replica of
   the model on its share of every global batch; the trainer sums the gradients through the
   context's allreduce hook, which this file implements on MPI in a few lines. It checks that R
   ranks end with the same bits as one process that takes the same global batch as R
   micro-batches, then (with --flownet) times F1-16 training steps for the scaling figures.
       mpicc -std=c99 -O2 examples/08_data_parallel_mpi.c -lm -lpthread -o dp && mpirun -np 2 ./dp
       mpirun -np 2 ./dp --flownet --global-batch 8 --steps 6 --threads 1                  */
#define _POSIX_C_SOURCE 200809L
#include <mpi.h>
#define SF_THREADS
#define SHAPEFLOW_IMPLEMENTATION
#include "../shapeflow.h"
#include <math.h>
#include <string.h>
#include <stdio.h>
#include <stdlib.h>

/* ------------------------------------------------------------------ the adapter: sf_mpi.h */
#include "sf_mpi.h"

/* ------------------------------------------------------------------ a small model: the bits check */
#define N_SAMPLES 512
#define HID 32
#define SHARD 16                 /* samples per shard; the global batch is SHARD x ranks */
typedef struct mlp {
    sf_params ps;
    float xs[N_SAMPLES * 3], ys[N_SAMPLES], bx[SHARD * 3], by[SHARD];
    int32_t perm[N_SAMPLES];
    int perm_epoch;
} mlp;

static void mlp_init(sf_context *ctx, mlp *m)
{
    int s1[2] = {HID, 3}, s2[2] = {1, HID}, b1[1] = {HID}, b2[1] = {1}, i;
    sf_rng rng;
    memset(m, 0, sizeof *m);
    m->perm_epoch = -1;
    sf_rng_seed(&rng, 42, 0);
    for (i = 0; i < N_SAMPLES; i++) {
        float *x = m->xs + 3 * i;
        x[0] = 2 * sf_rng_uniform(&rng) - 1; x[1] = 2 * sf_rng_uniform(&rng) - 1; x[2] = 2 * sf_rng_uniform(&rng) - 1;
        m->ys[i] = sinf(3 * x[0]) * cosf(2 * x[1]) + x[2] * x[2];
    }
    sf_init_xavier_uniform(sf_params_add(ctx, &m->ps, "l1.weight", 2, s1), &rng);
    sf_params_add(ctx, &m->ps, "l1.bias", 1, b1);
    sf_init_xavier_uniform(sf_params_add(ctx, &m->ps, "l2.weight", 2, s2), &rng);
    sf_params_add(ctx, &m->ps, "l2.bias", 1, b2);
}

/* shard s of the global batch of step `index`, from the epoch's permutation */
static sf_result mlp_batch(void *user, sf_context *ctx, const sf_train_batch *b)
{
    mlp *m = (mlp *)user;
    int j;
    (void)ctx;
    if (m->perm_epoch != b->epoch) { sf_train_permutation(9, b->epoch, N_SAMPLES, m->perm); m->perm_epoch = b->epoch; }
    for (j = 0; j < SHARD; j++) {
        int k = m->perm[((size_t)b->index * SHARD * b->n_shards + (size_t)b->shard * SHARD + j) % N_SAMPLES];
        memcpy(m->bx + 3 * j, m->xs + 3 * k, 3 * sizeof(float));
        m->by[j] = m->ys[k];
    }
    return SF_OK;
}

static sf_tensor *mlp_loss(void *user, sf_tape *t, const sf_train_batch *b, sf_train_metrics *metrics)
{
    mlp *m = (mlp *)user;
    int sx[2] = {SHARD, 3}, sy[2] = {SHARD, 1};
    sf_tensor *h = sf_tanh(t, sf_linear(t, sf_tape_from(t, 2, sx, m->bx), sf_params_find(&m->ps, "l1.weight"), sf_params_find(&m->ps, "l1.bias")));
    (void)b; (void)metrics;
    return sf_mse(t, sf_linear(t, h, sf_params_find(&m->ps, "l2.weight"), sf_params_find(&m->ps, "l2.bias")), sf_tape_from(t, 2, sy, m->by));
}

static void mlp_options(mlp *m, int steps, int accumulate, sf_trainer_options *o)
{
    memset(o, 0, sizeof *o);
    o->params = &m->ps;
    o->batch = mlp_batch;
    o->loss = mlp_loss;
    o->user = m;
    o->steps_per_epoch = 8;
    o->batch_size = SHARD;
    o->accumulate = accumulate;
    o->max_steps = steps;
    o->adam.lr = 1e-2f;
    o->clip_norm = 1.0f;
}

static int check_bits(sf_mpi *mpi, int steps)
{
    sf_context ctx = {SF_OK, {0}, NULL, NULL, NULL, 0, NULL, NULL, 0, 0}, solo = ctx;
    static mlp dist, ref;
    sf_trainer td, tref;
    sf_trainer_options o;
    int i, bad = 0, any_bad = 0;
    sf_mpi_attach(&ctx, mpi, MPI_COMM_WORLD);
    mlp_init(&ctx, &dist);
    mlp_options(&dist, steps, 1, &o);
    if (sf_trainer_init(&ctx, &td, &o) != SF_OK || sf_trainer_run(&td) != SF_OK) { fprintf(stderr, "rank %d: %s\n", mpi->rank, ctx.message); return 1; }
    /* the reference: this process alone, the global batch as `size` micro-batches */
    mlp_init(&solo, &ref);
    mlp_options(&ref, steps, mpi->size, &o);
    if (sf_trainer_init(&solo, &tref, &o) != SF_OK || sf_trainer_run(&tref) != SF_OK) { fprintf(stderr, "rank %d: %s\n", mpi->rank, solo.message); return 1; }
    for (i = 0; i < dist.ps.count; i++)
        bad += memcmp(dist.ps.tensors[i]->data, ref.ps.tensors[i]->data, dist.ps.tensors[i]->size * sizeof(float)) != 0;
    for (i = 0; i < td.opt.state.count; i++)
        bad += memcmp(td.opt.state.tensors[i]->data, tref.opt.state.tensors[i]->data, td.opt.state.tensors[i]->size * sizeof(float)) != 0;
    MPI_Allreduce(&bad, &any_bad, 1, MPI_INT, MPI_SUM, MPI_COMM_WORLD);
    if (mpi->rank == 0) {
        printf("08_data_parallel_mpi: %d ranks x %d samples = a global batch of %d, %d steps of Adam with clipping\n",
               mpi->size, SHARD, SHARD * mpi->size, steps);
        printf("  loss at the end: %.6f (%d ranks), %.6f (one process, %d micro-batches)\n", td.last_loss, mpi->size, tref.last_loss, mpi->size);
        printf("  parameters and Adam moments on every rank equal the one-process run's: %s\n", any_bad ? "NO" : "bit for bit");
        printf("%s mpi_bits_equal_single_process\n", any_bad ? "FAIL" : "PASS");
    }
    sf_trainer_release(&td); sf_trainer_release(&tref);
    sf_params_free(&dist.ps); sf_params_free(&ref.ps);
    sf_context_release(&ctx); sf_context_release(&solo);
    return any_bad != 0;
}

/* ------------------------------------------------------------------ F1-16 timing */
typedef struct steptimes { double t[64]; int n; double last; } steptimes;
typedef struct flowjob { sf_flownet net; sf_tensor *vox, *intent, *target; sf_flownet_output out; steptimes st; } flowjob;

static sf_result flow_batch(void *user, sf_context *ctx, const sf_train_batch *b)
{
    flowjob *J = (flowjob *)user;
    sf_rng rng;
    size_t q;
    (void)ctx;
    sf_rng_seed(&rng, b->seed, 0);              /* random shapes: this is about speed */
    for (q = 0; q < J->vox->size; q++) J->vox->data[q] = sf_rng_uniform(&rng) < 0.2f ? 1.0f : 0.0f;
    for (q = 0; q < J->intent->size; q++) J->intent->data[q] = 0.5f * (float)sf_rng_below(&rng, 3);
    for (q = 0; q < J->target->size; q++) J->target->data[q] = 0.1f * (sf_rng_uniform(&rng) - 0.5f);
    return SF_OK;
}

static sf_tensor *flow_loss(void *user, sf_tape *t, const sf_train_batch *b, sf_train_metrics *m)
{
    flowjob *J = (flowjob *)user;
    (void)b; (void)m;
    if (sf_flownet_forward(t, &J->net, J->vox, J->intent, 1, &J->out) != SF_OK) return NULL;
    return sf_flownet_loss(t, &J->net, &J->out, J->target);
}

static int flow_progress(void *user, const sf_train_progress *p)
{
    steptimes *s = &((flowjob *)user)->st;
    double now = MPI_Wtime();
    if (p->step > 1 && s->n < 64) s->t[s->n++] = now - s->last;   /* step 1 warms up */
    s->last = now;
    return 0;
}
static int cmp_double(const void *a, const void *b) { double x = *(const double *)a, y = *(const double *)b; return x < y ? -1 : x > y; }

static int time_flownet(sf_mpi *mpi, int global_batch, int steps, int threads)
{
    sf_context ctx = {SF_OK, {0}, NULL, NULL, NULL, 0, NULL, NULL, 0, 0};
    sf_thread_pool *pool = threads > 1 ? sf_thread_pool_create(threads) : NULL;
    static flowjob J;
    sf_trainer tr;
    sf_trainer_options o;
    int per, sv[5], si[2];
    sf_mpi_attach(&ctx, mpi, MPI_COMM_WORLD);
    per = global_batch / mpi->size;
    if (per * mpi->size != global_batch) { if (mpi->rank == 0) fprintf(stderr, "the global batch must split evenly over the ranks\n"); return 2; }
    if (pool) sf_context_set_thread_pool(&ctx, pool);
    if (sf_flownet_init(&ctx, &J.net, SF_FLOW_F1_16, NULL) != SF_OK) { fprintf(stderr, "%s\n", ctx.message); return 1; }
    sv[0] = per; sv[1] = 1; sv[2] = sv[3] = sv[4] = J.net.res;
    si[0] = per; si[1] = J.net.n_intentions;
    J.vox = sf_tensor_create(&ctx, 5, sv, 0);
    J.intent = sf_tensor_create(&ctx, 2, si, 0);
    sv[1] = 3;
    J.target = sf_tensor_create(&ctx, 5, sv, 0);
    memset(&o, 0, sizeof o);
    o.params = &J.net.params;
    o.buffers = &J.net.buffers;
    o.batch = flow_batch;
    o.loss = flow_loss;
    o.progress = flow_progress;
    o.user = &J;
    o.steps_per_epoch = 1000;
    o.batch_size = per;
    o.max_steps = steps + 1;
    o.adam.lr = 2e-4f; o.adam.beta1 = 0.5f; o.adam.beta2 = 0.999f;   /* the paper's */
    J.st.last = MPI_Wtime();
    /* the progress callback runs on rank 0 only */
    if (sf_trainer_init(&ctx, &tr, &o) != SF_OK || sf_trainer_run(&tr) != SF_OK) { fprintf(stderr, "rank %d: %s\n", mpi->rank, ctx.message); return 1; }
    if (mpi->rank == 0 && J.st.n > 0) {
        qsort(J.st.t, (size_t)J.st.n, sizeof J.st.t[0], cmp_double);
        printf("{\"bench\":\"data_parallel\",\"net\":\"F1-16\",\"ranks\":%d,\"threads_per_rank\":%d,\"global_batch\":%d,"
               "\"steps\":%d,\"median_step_ms\":%.1f,\"min_step_ms\":%.1f}\n",
               mpi->size, threads, global_batch, J.st.n, 1e3 * J.st.t[J.st.n / 2], 1e3 * J.st.t[0]);
    }
    sf_trainer_release(&tr);
    sf_flownet_free(&J.net);
    sf_tensor_destroy(J.vox); sf_tensor_destroy(J.intent); sf_tensor_destroy(J.target);
    sf_context_release(&ctx);
    if (pool) sf_thread_pool_destroy(pool);
    return 0;
}

int main(int argc, char **argv)
{
    sf_mpi mpi;
    int i, flownet = 0, global_batch = 8, steps = 6, threads = 1, rc;
    MPI_Init(&argc, &argv);
    for (i = 1; i < argc; i++) {
        if (strcmp(argv[i], "--flownet") == 0) flownet = 1;
        else if (strcmp(argv[i], "--global-batch") == 0 && i + 1 < argc) global_batch = atoi(argv[++i]);
        else if (strcmp(argv[i], "--steps") == 0 && i + 1 < argc) steps = atoi(argv[++i]);
        else if (strcmp(argv[i], "--threads") == 0 && i + 1 < argc) threads = atoi(argv[++i]);
        else { fprintf(stderr, "usage: %s [--flownet [--global-batch B] [--steps N] [--threads T]]\n", argv[0]); MPI_Finalize(); return 2; }
    }
    if (global_batch < 1 || steps < 1 || steps > 60 || threads < 1 || threads > 64) { fprintf(stderr, "bad option value\n"); MPI_Finalize(); return 2; }
    memset(&mpi, 0, sizeof mpi);
    rc = flownet ? time_flownet(&mpi, global_batch, steps, threads) : check_bits(&mpi, 200);
    free(mpi.gathered);
    MPI_Finalize();
    return rc;
}
