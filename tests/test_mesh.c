/* Mesh: every loader reads every saver's output, format details of real files, a table of
   malformed inputs with the error each must give, cleaning, and the geometry helpers. */
#define SHAPEFLOW_IMPLEMENTATION
#include "../shapeflow.h"
#include <math.h>
#include <stdio.h>
#include <string.h>
#include "sf_test.h"
#include "mesh_shapes.h"
#include <stdlib.h>

static sf_context ctx;


static sf_result load_text(const char *text, const char *name, sf_mesh *m)
{
    return sf_mesh_load_memory(&ctx, text, strlen(text), name, NULL, m, NULL);
}

/* A small colored mesh with normals and awkward coordinates (tiny, huge, negative zero). */
static void make_test_mesh(sf_mesh *m)
{
    const float c[3] = {0.1f, -2.5f, 1e-3f};
    int i;
    make_sphere(&ctx, m, 5, 7, 1.3f, c);
    m->positions[0] = 1e-30f;
    m->positions[4] = -0.0f;
    m->positions[5] = 123456.789f;
    sf_mesh_compute_normals(&ctx, m);
    m->colors = (unsigned char *)malloc(4 * (size_t)m->n_vertices);
    for (i = 0; i < 4 * m->n_vertices; i++) m->colors[i] = (unsigned char)(i * 37 + 11);
}

static void test_every_loader_reads_every_saver(void)
{
    sf_mesh m, back;
    struct { sf_mesh_format f; int ascii, big; const char *name; int faces, colors, normals; } fm[] = {
        {SF_MESH_OBJ, 0, 0, "x.obj", 1, 1, 1}, {SF_MESH_OFF, 0, 0, "x.off", 1, 1, 1},
        {SF_MESH_PLY, 1, 0, "x.ply", 1, 1, 1}, {SF_MESH_PLY, 0, 0, "x.ply", 1, 1, 1},
        {SF_MESH_PLY, 0, 1, "x.ply", 1, 1, 1}, {SF_MESH_XYZ, 0, 0, "x.xyz", 0, 0, 1}};
    int k;
    make_test_mesh(&m);
    for (k = 0; k < 6; k++) {
        sft_buf b = {NULL, 0, 0, 0};
        sf_mesh_save_options so;
        int ok;
        memset(&so, 0, sizeof so);
        so.format = fm[k].f; so.ascii = fm[k].ascii; so.big_endian = fm[k].big;
        CHECK(sf_mesh_save_to_func(&ctx, &m, &so, sft_buf_write, &b) == SF_OK);
        /* detected from the name, and again from the contents alone (no extension) */
        CHECK(sf_mesh_load_memory(&ctx, b.p, b.len, fm[k].name, NULL, &back, NULL) == SF_OK);
        ok = back.n_vertices == m.n_vertices && memcmp(back.positions, m.positions, 12 * (size_t)m.n_vertices) == 0;
        if (fm[k].faces) ok &= back.n_faces == m.n_faces && memcmp(back.faces, m.faces, 12 * (size_t)m.n_faces) == 0;
        if (fm[k].colors) ok &= back.colors && (fm[k].f == SF_MESH_OBJ ? 1 : memcmp(back.colors, m.colors, 4 * (size_t)m.n_vertices) == 0);
        if (fm[k].f == SF_MESH_OBJ && back.colors) {  /* OBJ keeps RGB only */
            int i;
            for (i = 0; i < m.n_vertices; i++) ok &= memcmp(back.colors + 4 * i, m.colors + 4 * i, 3) == 0;
        }
        if (fm[k].normals && fm[k].f != SF_MESH_OBJ) ok &= back.normals && memcmp(back.normals, m.normals, 12 * (size_t)m.n_vertices) == 0;
        if (!ok) printf("  format %d (ascii %d, big %d) did not round-trip\n", k, fm[k].ascii, fm[k].big);
        CHECK(ok);
        sf_mesh_free(&back);
        if (fm[k].f != SF_MESH_XYZ) {
            CHECK(sf_mesh_load_memory(&ctx, b.p, b.len, "noext", NULL, &back, NULL) == SF_OK);
            CHECK(back.n_vertices == m.n_vertices && back.n_faces == m.n_faces);
            sf_mesh_free(&back);
        }
        free(b.p);
    }
    sf_mesh_free(&m);
}

static void test_obj_features(void)
{
    sf_mesh m;
    sf_mesh_load_report rep;
    const char *obj =
        "# comment\n"
        "mtllib x.mtl\no thing\n"
        "v 0 0 0\nv 1 0 0 1.0\nv 1 1 0\nv 0 1 0\n"
        "vt 0 0\nvn 0 0 1\n"
        "g group\nusemtl m\ns off\n"
        "f 1/1/1 2/1/1 3/1/1 4/1/1\n"       /* a quad: two fan triangles */
        "f -4//1 -2//1 -1//1\n"             /* negative = relative to the vertices so far */
        "l 1 2\n";
    CHECK(sf_mesh_load_memory(&ctx, obj, strlen(obj), "t.obj", NULL, &m, &rep) == SF_OK);
    CHECK(m.n_vertices == 4 && m.n_faces == 3 && rep.polygons_triangulated == 1 && !m.colors);
    CHECK(m.faces[0] == 0 && m.faces[1] == 1 && m.faces[2] == 2 && m.faces[3] == 0 && m.faces[4] == 2 && m.faces[5] == 3);
    CHECK(m.faces[6] == 0 && m.faces[7] == 2 && m.faces[8] == 3);
    sf_mesh_free(&m);
    /* vertex colors (the common "v x y z r g b" extension) */
    CHECK(load_text("v 0 0 0 1 0 0\nv 1 0 0 0 1 0\nv 0 1 0 0 0 0.5\nf 1 2 3\n", "c.obj", &m) == SF_OK);
    CHECK(m.colors && m.colors[0] == 255 && m.colors[5] == 255 && m.colors[10] == 128 && m.colors[3] == 255);
    sf_mesh_free(&m);
}

static void test_off_features(void)
{
    sf_mesh m;
    CHECK(load_text("# leading comment\nCOFF\n# counts next\n3 1 0\n0 0 0 255 0 0 255\n1 0 0 0 255 0 128 # a comment\n0 1 0 0 0 255 255\n3 0 1 2 10 20 30\n", "c.off", &m) == SF_OK);
    CHECK(m.n_vertices == 3 && m.n_faces == 1 && m.colors && m.colors[0] == 255 && m.colors[7] == 128 && m.colors[10] == 255);
    sf_mesh_free(&m);
    CHECK(load_text("NOFF 3 1 0\n0 0 0 0 0 1\n1 0 0 0 0 1\n0 1 0 0 0 1\n3 0 1 2\n", "n.off", &m) == SF_OK);
    CHECK(m.normals && m.normals[2] == 1.0f && m.normals[8] == 1.0f);
    sf_mesh_free(&m);
    CHECK(load_text("OFF\n4 1 0\n0 0 0\n1 0 0\n1 1 0\n0 1 0\n4 0 1 2 3\n", "q.off", &m) == SF_OK);
    CHECK(m.n_faces == 2);
    sf_mesh_free(&m);
}

static void test_ply_features(void)
{
    sf_mesh m;
    const char *ascii =
        "ply\r\nformat ascii 1.0\r\ncomment any order of properties\r\n"
        "element vertex 3\r\nproperty uchar red\r\nproperty float z\r\nproperty double x\r\nproperty int flags\r\n"
        "property float y\r\nproperty uchar green\r\nproperty uchar blue\r\n"
        "element face 1\r\nproperty uint material\r\nproperty list uint int vertex_indices\r\n"
        "element edge 1\r\nproperty list uchar int vertex_index\r\nend_header\r\n"
        "255 3 1 7 2 0 0\r\n0 6 4 7 5 255 0\r\n0 9 7 7 8 0 255\r\n"
        "4 3 0 1 2\r\n2 0 1\r\n";
    unsigned char bin[512];
    const char *hdr = "ply\nformat binary_big_endian 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
                      "element face 1\nproperty list ushort uint vertex_indices\nend_header\n";
    size_t n = strlen(hdr);
    int i, k;
    CHECK(load_text(ascii, "a.ply", &m) == SF_OK);
    CHECK(m.n_vertices == 3 && m.n_faces == 1 && m.positions[0] == 1 && m.positions[1] == 2 && m.positions[2] == 3);
    CHECK(m.colors && m.colors[0] == 255 && m.colors[5] == 255 && m.colors[10] == 255 && m.colors[3] == 255);
    sf_mesh_free(&m);
    memcpy(bin, hdr, n);
    for (i = 0; i < 9; i++) {          /* big-endian floats 0..8 */
        float f = (float)i;
        uint32_t u;
        memcpy(&u, &f, 4);
        for (k = 0; k < 4; k++) bin[n++] = (unsigned char)(u >> (24 - 8 * k));
    }
    bin[n++] = 0; bin[n++] = 3;        /* ushort 3 */
    for (i = 0; i < 3; i++) { bin[n++] = 0; bin[n++] = 0; bin[n++] = 0; bin[n++] = (unsigned char)(2 - i); }
    CHECK(sf_mesh_load_memory(&ctx, bin, n, "b.ply", NULL, &m, NULL) == SF_OK);
    CHECK(m.n_vertices == 3 && m.positions[8] == 8.0f && m.faces[0] == 2 && m.faces[2] == 0);
    sf_mesh_free(&m);
    /* one byte short */
    CHECK(sf_mesh_load_memory(&ctx, bin, n - 1, "b.ply", NULL, &m, NULL) == SF_ERR_FORMAT && strstr(ctx.message, "b.ply: byte"));
}

/* Malformed inputs: each must fail with its error and a message that names the place. */
static void test_malformed_inputs(void)
{
    struct { const char *name, *text; sf_result want; const char *msg; } cases[] = {
        {"e.obj", "", SF_ERR_FORMAT, "no vertices"},
        {"e.obj", "# only a comment\n", SF_ERR_FORMAT, "no vertices"},
        {"v.obj", "v 1 2\n", SF_ERR_FORMAT, "v.obj:1: a vertex needs 3 coordinates"},
        {"v.obj", "v 1 2 x\n", SF_ERR_FORMAT, "needs 3 coordinates"},
        {"v.obj", "v 1 2 3 4 5 6 7 8\n", SF_ERR_FORMAT, "unexpected text"},
        {"n.obj", "v 0 0 0\nv nan 0 0\n", SF_ERR_FORMAT, "needs 3 coordinates"},
        {"i.obj", "v 0 0 0\nv 1e39 0 0\n", SF_ERR_FORMAT, "i.obj:2: vertex 1 has a NaN, infinite or out-of-float-range"},
        {"f.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 4\n", SF_ERR_FORMAT, "f.obj:4: face 0 uses vertex 3, outside [0, 3)"},
        {"f.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 0\n", SF_ERR_FORMAT, "index 0"},
        {"f.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 -5 2\n", SF_ERR_FORMAT, "outside"},
        {"f.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2\n", SF_ERR_FORMAT, "has 2 corners"},
        {"f.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 a 2\n", SF_ERR_FORMAT, "bad face corner"},
        {"f.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 99999999999999\n", SF_ERR_FORMAT, "bad face corner"},
        {"o.off", "OFF\n", SF_ERR_FORMAT, "expected the counts"},
        {"o.off", "OFF\n-1 0 0\n", SF_ERR_FORMAT, "do not fit"},
        {"o.off", "OFF\n100000000 1 0\n0 0 0\n", SF_ERR_FORMAT, "do not fit"},
        {"o.off", "OFF\n3 1 0\n0 0 0\n1 0 0\n", SF_ERR_FORMAT, "vertex 2: expected 3 coordinates"},
        {"o.off", "OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1\n", SF_ERR_FORMAT, "face 0: expected 3 indices"},
        {"o.off", "OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 3\n", SF_ERR_FORMAT, "uses vertex 3"},
        {"o.off", "OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n-3 0 1 2\n", SF_ERR_FORMAT, "corner count -3"},
        {"o.off", "OFF\n3 1 0\n0 0 inf\n1 0 0\n0 1 0\n3 0 1 2\n", SF_ERR_FORMAT, "expected 3 coordinates"},
        {"o.off", "4OFF\n1 0 0\n0 0 0 0\n", SF_ERR_UNSUPPORTED, "variant '4OFF'"},
        {"o.off", "OFX\n1 0 0\n", SF_ERR_FORMAT, "not an OFF file"},
        {"p.ply", "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\n", SF_ERR_FORMAT, "no end_header"},
        {"p.ply", "ply\nelement vertex 1\nproperty float x\nend_header\n0\n", SF_ERR_FORMAT, "no format line"},
        {"p.ply", "ply\nformat binary_middle_endian 1.0\nend_header\n", SF_ERR_FORMAT, "unknown PLY format"},
        {"p.ply", "ply\nformat ascii 1.0\nelement vertex 1\nproperty quad x\nend_header\n", SF_ERR_FORMAT, "unknown property type 'quad'"},
        {"p.ply", "ply\nformat ascii 1.0\nproperty float x\nend_header\n", SF_ERR_FORMAT, "property before any element"},
        {"p.ply", "ply\nformat ascii 1.0\nelement vertex -2\nend_header\n", SF_ERR_FORMAT, "bad element line"},
        {"p.ply", "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nend_header\n1 2\n", SF_ERR_FORMAT, "lacks x, y or z"},
        {"p.ply", "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\nelement face 1\nproperty list float int vertex_indices\nend_header\n", SF_ERR_FORMAT, "must be an integer type"},
        {"p.ply", "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\nelement face 1\nproperty list uchar float vertex_indices\nend_header\n0 0 0\n3 0 0 0\n", SF_ERR_FORMAT, "indices must have an integer type"},
        {"p.ply", "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\nelement face 1\nproperty int foo\nend_header\n0 0 0\n1\n", SF_ERR_FORMAT, "no vertex_indices list"},
        {"p.ply", "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\nend_header\n0 0 0\n1 1\n", SF_ERR_FORMAT, "in vertex 1"},
        {"p.ply", "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n0 1 0\n3 0 1 7\n", SF_ERR_FORMAT, "uses vertex 7"},
        {"p.ply", "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n0 1 0\n-1 0 1 2\n", SF_ERR_FORMAT, "bad list length"},
        {"p.ply", "ply\nformat binary_little_endian 1.0\nelement vertex 100000000\nproperty float x\nproperty float y\nproperty float z\nend_header\n", SF_ERR_FORMAT, "need at least 1200000000 bytes"},
        {"p.ply", "ply\nformat ascii 1.0\nelement vertex 999999999\nproperty float x\nend_header\n", SF_ERR_FORMAT, "bad element line"},
        {"p.ply", "ply\nformat ascii 1.0\nwhatever\nend_header\n", SF_ERR_FORMAT, "unknown header line 'whatever'"},
        {"x.xyz", "1 2\n", SF_ERR_FORMAT, "x.xyz:1: a point needs 3 coordinates"},
        /* found by the fuzzer: a face index too large for any integer type */
        {"p.ply", "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n0 1 0\n3 0 1e39 2\n", SF_ERR_FORMAT, "face 0 uses vertex -1"},
        {"p.ply", "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\nproperty float nx\nproperty float ny\nproperty float nz\nend_header\n0 0 0 1e300 0 0\n", SF_OK, ""},
        {"p.ply", "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\nend_header\n0 0 nan\n", SF_ERR_FORMAT, "truncated or non-numeric"},
        {"p.ply", "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\nend_header\n0 0 1e300\n", SF_ERR_FORMAT, "out-of-float-range"},
    };
    int i, n = (int)(sizeof cases / sizeof cases[0]);
    for (i = 0; i < n; i++) {
        sf_mesh m;
        sf_result r = load_text(cases[i].text, cases[i].name, &m);
        if (r == SF_OK) sf_mesh_free(&m);
        if (r != cases[i].want || !strstr(ctx.message, cases[i].msg)) {
            printf("  case %d (%s): got %s '%s', want %s '%s'\n", i, cases[i].name, sf_result_name(r), r ? ctx.message : "",
                   sf_result_name(cases[i].want), cases[i].msg);
            CHECK(0);
        }
    }
    CHECK(n >= 30);
    {
        /* a NUL byte inside a text file */
        const char t[] = "v 0 0 0\n\0v 1 1 1\n";
        sf_mesh m;
        CHECK(sf_mesh_load_memory(&ctx, t, sizeof t - 1, "nul.obj", NULL, &m, NULL) == SF_ERR_FORMAT && strstr(ctx.message, "byte 8"));
    }
}

/* Every prefix of a binary PLY is refused (its counts no longer fit); every prefix of the text
   formats either loads or is refused, never read out of bounds (this runs under ASan). */
static void test_truncated_files(void)
{
    sf_mesh m, back;
    sf_mesh_save_options so;
    int k, bad = 0;
    sf_mesh_format fmts[3] = {SF_MESH_PLY, SF_MESH_OFF, SF_MESH_OBJ};
    const char *names[3] = {"t.ply", "t.off", "t.obj"};
    make_test_mesh(&m);
    for (k = 0; k < 3; k++) {
        sft_buf b = {NULL, 0, 0, 0};
        size_t cut;
        memset(&so, 0, sizeof so);
        so.format = fmts[k];
        sf_mesh_save_to_func(&ctx, &m, &so, sft_buf_write, &b);
        for (cut = 0; cut < b.len; cut += (k == 0 ? 1 : 7)) {
            unsigned char *copy = (unsigned char *)malloc(cut + 1);
            sf_result r;
            memcpy(copy, b.p, cut);
            r = sf_mesh_load_memory(&ctx, copy, cut, names[k], NULL, &back, NULL);
            if (r == SF_OK) { bad |= k == 0; sf_mesh_free(&back); }
            else bad |= strstr(ctx.message, names[k]) == NULL;   /* the message names the file */
            free(copy);
        }
        free(b.p);
    }
    CHECK(!bad);
    sf_mesh_free(&m);
}

static void test_drop_invalid_faces_option(void)
{
    sf_mesh m;
    sf_mesh_load_options o;
    sf_mesh_load_report rep;
    const char *t = "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\nf 1 2 9\nf 1 2\n";
    memset(&o, 0, sizeof o);
    o.drop_invalid_faces = 1;
    CHECK(sf_mesh_load_memory(&ctx, t, strlen(t), "d.obj", &o, &m, &rep) == SF_OK);
    CHECK(m.n_faces == 1 && rep.faces_dropped == 2);
    sf_mesh_free(&m);
}

static void test_clean(void)
{
    sf_mesh m;
    sf_mesh_clean_report rep;
    int32_t map[6];
    /* faces: good, out of range, repeated vertex, zero area (collinear), good; vertex 5 unused */
    const float pos[18] = {0, 0, 0, 1, 0, 0, 0, 1, 0, 2, 0, 0, 0, 0, 1, 9, 9, 9};
    const int32_t faces[15] = {0, 1, 2, 0, 1, 7, 0, 0, 2, 0, 1, 3, 0, 2, 4};
    sf_mesh_alloc(&ctx, &m, 6, 5, 0, 1);
    memcpy(m.positions, pos, sizeof pos);
    memcpy(m.faces, faces, sizeof faces);
    m.colors[5 * 4] = 77;
    m.colors[4 * 4] = 44;
    CHECK(sf_mesh_validate(&ctx, &m) == SF_ERR_RANGE && strstr(ctx.message, "face 1 uses vertex 7"));
    CHECK(sf_mesh_clean(&ctx, &m, 1, NULL, &rep) == SF_OK && m.n_faces == 5);   /* dry run changes nothing */
    CHECK(rep.faces_out_of_range == 1 && rep.faces_repeated_vertex == 1 && rep.faces_zero_area == 1 && rep.vertices_unreferenced == 2);
    CHECK(sf_mesh_clean(&ctx, &m, 0, map, &rep) == SF_OK);
    CHECK(m.n_faces == 2 && m.n_vertices == 4 && sf_mesh_validate(&ctx, &m) == SF_OK);
    CHECK(map[0] == 0 && map[1] == 1 && map[2] == 2 && map[3] == -1 && map[4] == 3 && map[5] == -1);
    CHECK(m.faces[3] == 0 && m.faces[4] == 2 && m.faces[5] == 3 && m.positions[11] == 1.0f && m.colors[3 * 4] == 44);
    sf_mesh_free(&m);
}

static void test_geometry(void)
{
    sf_mesh m, s2;
    sf_mesh_edges e;
    sf_graph g;
    float lo[3], hi[3], center[3], scale;
    int32_t comp[200];
    int nc, i, boundary = 0, nonmanifold = 0;
    const float c0[3] = {0, 0, 0}, c1[3] = {5, 0, 0};
    CHECK(load_text("OFF\n8 6 0\n0 0 0\n1 0 0\n1 1 0\n0 1 0\n0 0 1\n1 0 1\n1 1 1\n0 1 1\n"
                    "4 0 3 2 1\n4 4 5 6 7\n4 0 1 5 4\n4 1 2 6 5\n4 2 3 7 6\n4 3 0 4 7\n", "cube.off", &m) == SF_OK);
    CHECK_NEAR(sf_mesh_area(&m), 6.0, 1e-12);
    sf_mesh_bounds(&m, lo, hi);
    CHECK(lo[0] == 0 && hi[2] == 1);
    CHECK(sf_mesh_compute_normals(&ctx, &m) == SF_OK);
    /* outward normals at the corners: by symmetry along the diagonal (each corner touches
       one or two triangles of each of its three faces, so weights differ: check the sign and
       the unit length) */
    for (i = 0; i < 8; i++) {
        float *n = m.normals + 3 * i, *p = m.positions + 3 * i;
        CHECK_NEAR(n[0] * n[0] + n[1] * n[1] + n[2] * n[2], 1.0, 1e-6);
        CHECK((n[0] > 0) == (p[0] > 0.5f) && (n[1] > 0) == (p[1] > 0.5f) && (n[2] > 0) == (p[2] > 0.5f));
    }
    CHECK(sf_mesh_edges_build(&ctx, &m, &e) == SF_OK && e.n_edges == 18);   /* 12 cube edges + 6 diagonals */
    for (i = 0; i < e.n_edges; i++) CHECK(e.face_count[i] == 2);
    sf_mesh_edges_free(&e);
    CHECK_NEAR(sf_mesh_mean_edge_length(&ctx, &m), (12 + 6 * sqrt(2.0)) / 18, 1e-6);
    CHECK(sf_mesh_normalize(&ctx, &m, center, &scale) == SF_OK);
    CHECK_NEAR(center[0], 0.5, 1e-6);
    CHECK_NEAR(sf_mesh_area(&m), 1.0, 1e-6);
    sf_mesh_free(&m);
    /* an open strip (boundary) with one edge shared by three faces (non-manifold) */
    CHECK(load_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nv 0 0 1\nf 1 2 3\nf 2 4 3\nf 2 3 5\n", "nm.obj", &m) == SF_OK);
    CHECK(sf_mesh_edges_build(&ctx, &m, &e) == SF_OK);
    for (i = 0; i < e.n_edges; i++) { boundary += e.face_count[i] == 1; nonmanifold += e.face_count[i] > 2; }
    CHECK(e.n_edges == 7 && boundary == 6 && nonmanifold == 1);
    sf_mesh_edges_free(&e);
    sf_mesh_free(&m);
    /* components */
    make_sphere(&ctx, &m, 6, 8, 1.0f, c0);
    make_sphere(&ctx, &s2, 4, 5, 0.5f, c1);
    mesh_append(&ctx, &m, &s2);
    CHECK(sf_mesh_graph(&ctx, &m, &g) == SF_OK && m.n_vertices <= 200);
    CHECK(sf_graph_components(&ctx, &g, comp, &nc) == SF_OK && nc == 2 && comp[0] == 0 && comp[m.n_vertices - 1] == 1);
    for (i = 0; i < g.offsets[g.n_nodes]; i++) CHECK(g.weights[i] > 0);
    sf_graph_free(&g);
    sf_mesh_free(&s2);
    sf_mesh_free(&m);
}

static void test_surface_sampling(void)
{
    sf_mesh m;
    sf_surface_sample *s = (sf_surface_sample *)malloc(sizeof(sf_surface_sample) * 40000), *s2;
    sf_rng rng;
    int i, in_big = 0, ok = 1;
    /* two triangles with areas 1 and 3 (and a zero-area one that must never be picked) */
    CHECK(load_text("v 0 0 0\nv 2 0 0\nv 0 1 0\nv 0 0 0\nv 6 0 0\nv 0 0 1\nv 1 1 1\nv 2 2 2\nv 3 3 3\n"
                    "f 1 2 3\nf 7 8 9\nf 4 5 6\n", "s.obj", &m) == SF_OK);
    sf_rng_seed(&rng, 3, 0);
    CHECK(sf_mesh_sample_surface(&ctx, &m, 40000, &rng, s) == SF_OK);
    for (i = 0; i < 40000; i++) {
        float b = s[i].bary[0] + s[i].bary[1] + s[i].bary[2];
        ok &= s[i].face != 1 && fabsf(b - 1) < 1e-6f && s[i].bary[0] >= 0 && s[i].bary[1] >= 0 && s[i].bary[2] >= 0;
        if (s[i].face == 2) { in_big++; ok &= fabsf(s[i].point[1]) < 1e-6f; }
    }
    CHECK(ok);
    /* Binomial(40000, 3/4): sd = 87; 5 sd = 433 */
    CHECK(abs(in_big - 30000) < 433);
    s2 = (sf_surface_sample *)malloc(sizeof(sf_surface_sample) * 100);
    sf_rng_seed(&rng, 3, 0);
    sf_mesh_sample_surface(&ctx, &m, 100, &rng, s2);
    CHECK(memcmp(s, s2, sizeof(sf_surface_sample) * 100) == 0);   /* deterministic */
    free(s); free(s2);
    sf_mesh_free(&m);
}

/* The real meshes of ../shared/data, when present (the suite must pass without them). */
static void test_real_files(void)
{
    struct { const char *file; int nv, nf; } files[] = {
        {"../shared/data/meshes/bunny.obj", 1839, 3674}, {"../shared/data/meshes/dino.off", 3916, 7828},
        {"../shared/data/meshes/hippo1.ply", 6104, 0}, {"../shared/data/meshes/kitten.xyz", 5210, 0},
        {"../shared/data/meshes/cube_quad.off", 8, 12}, {"../shared/data/meshes/blobby_3cc.off", 1820, 3417}};
    int i;
    FILE *f = fopen(files[0].file, "rb");
    if (!f) { printf("  (../shared/data not present: skipped)\n"); return; }
    fclose(f);
    for (i = 0; i < 6; i++) {
        sf_mesh m;
        sf_result r = sf_mesh_load(&ctx, files[i].file, NULL, &m, NULL);
        if (r != SF_OK || m.n_vertices != files[i].nv || m.n_faces != files[i].nf) {
            printf("  %s: %s, %d vertices, %d faces\n", files[i].file, r ? ctx.message : "ok", m.n_vertices, m.n_faces);
            CHECK(0);
        }
        if (r == SF_OK) sf_mesh_free(&m);
    }
}

static void test_save_file_atomic(void)
{
    sf_mesh m;
    const float c[3] = {0, 0, 0};
    make_sphere(&ctx, &m, 4, 6, 1.0f, c);
    CHECK(sf_mesh_save(&ctx, "build/test_mesh_out.ply", &m, NULL) == SF_OK);
    CHECK(sf_mesh_save(&ctx, "build/test_mesh_out.stl", &m, NULL) == SF_ERR_INVALID);
    sf_mesh_free(&m);
    CHECK(sf_mesh_load(&ctx, "build/test_mesh_out.ply", NULL, &m, NULL) == SF_OK && m.n_faces == 2 * 6 * 3);
    sf_mesh_free(&m);
    CHECK(sf_mesh_load(&ctx, "build/no_such_file.obj", NULL, &m, NULL) == SF_ERR_IO && strstr(ctx.message, "no_such_file.obj"));
}

int main(void)
{
    RUN(test_every_loader_reads_every_saver);
    RUN(test_obj_features);
    RUN(test_off_features);
    RUN(test_ply_features);
    RUN(test_malformed_inputs);
    RUN(test_truncated_files);
    RUN(test_drop_invalid_faces_option);
    RUN(test_clean);
    RUN(test_geometry);
    RUN(test_surface_sampling);
    RUN(test_real_files);
    RUN(test_save_file_atomic);
    sf_context_release(&ctx);
    TEST_MAIN_END();
}
