/* sf_mpi.h: the context's allreduce hook on MPI, shared by examples/08_data_parallel_mpi.c and the
   CLI's MPI build (build/shapeflow-mpi). Include after <mpi.h> and shapeflow.h. */
#ifndef SF_MPI_ADAPTER_H
#define SF_MPI_ADAPTER_H
#include <stdlib.h>
/* Sums in rank order, 0 + 1 + 2 + ..., the same on every rank whatever MPI's reduction tree, so
   the result does not depend on the network or the MPI library. Two ranks need no order (a + b is
   b + a in IEEE arithmetic), so they take MPI_Allreduce, which moves half the data. */
typedef struct sf_mpi {
    MPI_Comm comm;
    int rank, size;
    float *gathered;             /* (size, chunk) */
    size_t chunk;
} sf_mpi;

static int sf_mpi_allreduce(void *user, float *data, size_t n)
{
    sf_mpi *m = (sf_mpi *)user;
    size_t off, j;
    int r;
    if (m->size == 1) return 0;
    for (off = 0; off < n; off += m->chunk) {
        size_t c = n - off < m->chunk ? n - off : m->chunk;
        if (m->size == 2) {
            if (MPI_Allreduce(MPI_IN_PLACE, data + off, (int)c, MPI_FLOAT, MPI_SUM, m->comm) != MPI_SUCCESS) return 1;
            continue;
        }
        if (MPI_Allgather(data + off, (int)c, MPI_FLOAT, m->gathered, (int)c, MPI_FLOAT, m->comm) != MPI_SUCCESS) return 1;
        for (j = 0; j < c; j++) {
            float s = m->gathered[j];
            for (r = 1; r < m->size; r++) s += m->gathered[(size_t)r * c + j];
            data[off + j] = s;
        }
    }
    return 0;
}

static int sf_mpi_attach(sf_context *ctx, sf_mpi *m, MPI_Comm comm)
{
    m->comm = comm;
    MPI_Comm_rank(comm, &m->rank);
    MPI_Comm_size(comm, &m->size);
    m->chunk = (size_t)1 << 22;                 /* 16 MB a message: counts stay far from INT_MAX */
    m->gathered = NULL;
    if (m->size > 2 && !(m->gathered = (float *)malloc(m->chunk * (size_t)m->size * sizeof(float)))) return 1;
    ctx->allreduce = sf_mpi_allreduce;
    ctx->allreduce_user = m;
    ctx->replica = m->rank;
    ctx->n_replicas = m->size;
    return 0;
}

#endif
