/* A GNC-side client of the lander camera, written from nodes/lander_camera/PROTOCOL.md alone:
 * ZeroMQ REQ + msgpack-c, no regolab. tests/lander_camera/test_protocol.py compiles and runs it.
 *
 *   hil_client ENDPOINT OUT.pgm ALTITUDE_M
 *
 * Asks `info` for the ground under the landing site, renders a 65 x 49 frame looking straight
 * down from ALTITUDE_M above it (north up), checks the reply (shape, dtype, altitude, the
 * range of the centre pixel, a lit image), writes the image as a 16-bit PGM, then sends two
 * bad requests (a camera below the terrain, an unknown field) and checks that each gets an
 * error and no image. Prints "centre_range=<m> altitude=<m> nonzero=<fraction>" and exits 0,
 * or names the failed check and exits 1.
 */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include <msgpack.h>
#include <zmq.h>

#define W 65
#define H 49

static void fail(const char *what) {
    fprintf(stderr, "hil_client: %s\n", what);
    exit(1);
}

static void pack_str(msgpack_packer *pk, const char *s) {
    size_t n = strlen(s);
    msgpack_pack_str(pk, n);
    msgpack_pack_str_body(pk, s, n);
}

/* the value of key in a map, NULL if absent */
static const msgpack_object *get(const msgpack_object *map, const char *key) {
    if (map->type != MSGPACK_OBJECT_MAP) return NULL;
    size_t n = strlen(key);
    for (uint32_t i = 0; i < map->via.map.size; i++) {
        const msgpack_object *k = &map->via.map.ptr[i].key;
        if (k->type == MSGPACK_OBJECT_STR && k->via.str.size == n && memcmp(k->via.str.ptr, key, n) == 0)
            return &map->via.map.ptr[i].val;
    }
    return NULL;
}

static double num(const msgpack_object *o, const char *what) {
    if (!o) fail(what);
    switch (o->type) {
    case MSGPACK_OBJECT_FLOAT32:
    case MSGPACK_OBJECT_FLOAT64: return o->via.f64;
    case MSGPACK_OBJECT_POSITIVE_INTEGER: return (double)o->via.u64;
    case MSGPACK_OBJECT_NEGATIVE_INTEGER: return (double)o->via.i64;
    default: fail(what);
    }
    return 0.0;
}

static int is_true(const msgpack_object *o) {
    return o && o->type == MSGPACK_OBJECT_BOOLEAN && o->via.boolean;
}

static int str_is(const msgpack_object *o, const char *s) {
    return o && o->type == MSGPACK_OBJECT_STR && o->via.str.size == strlen(s)
        && memcmp(o->via.str.ptr, s, o->via.str.size) == 0;
}

/* send one msgpack map, receive one: the reply is unpacked into *res (caller destroys) */
static void call(void *sock, msgpack_sbuffer *req, zmq_msg_t *msg, msgpack_unpacked *res) {
    if (zmq_send(sock, req->data, req->size, 0) < 0) fail("zmq_send");
    zmq_msg_init(msg);
    if (zmq_msg_recv(msg, sock, 0) < 0) fail("no reply (zmq_msg_recv timed out)");
    msgpack_unpacked_init(res);
    size_t off = 0;
    if (msgpack_unpack_next(res, zmq_msg_data(msg), zmq_msg_size(msg), &off) != MSGPACK_UNPACK_SUCCESS)
        fail("the reply is not msgpack");
    if (res->data.type != MSGPACK_OBJECT_MAP) fail("the reply is not a map");
}

/* a checked array of the reply: dtype, [rows, cols]; returns its bytes */
static const char *array(const msgpack_object *a, const char *dtype, size_t esize, const char *what) {
    if (!a || a->type != MSGPACK_OBJECT_MAP) fail(what);
    if (!str_is(get(a, "dtype"), dtype)) fail(what);
    const msgpack_object *shape = get(a, "shape");
    if (!shape || shape->type != MSGPACK_OBJECT_ARRAY || shape->via.array.size != 2
        || num(&shape->via.array.ptr[0], what) != H || num(&shape->via.array.ptr[1], what) != W)
        fail(what);
    const msgpack_object *data = get(a, "data");
    if (!data || data->type != MSGPACK_OBJECT_BIN || data->via.bin.size != (size_t)W * H * esize)
        fail(what);
    return data->via.bin.ptr;
}

/* the request of a nadir camera at C, north up; extra: 0 none, 1 an unknown field */
static void render_request(msgpack_sbuffer *sb, const double C[3], int extra) {
    msgpack_packer pk;
    msgpack_sbuffer_clear(sb);
    msgpack_packer_init(&pk, sb, msgpack_sbuffer_write);
    msgpack_pack_map(&pk, extra ? 8 : 7);
    pack_str(&pk, "op"); pack_str(&pk, "render");
    pack_str(&pk, "request_id"); msgpack_pack_int(&pk, 7);
    pack_str(&pk, "t"); msgpack_pack_double(&pk, 2.5);
    pack_str(&pk, "frame"); pack_str(&pk, "site_enu");
    /* R rows: the camera's x (east), y (down the image = south), z (down) in site_enu */
    static const double R[9] = {1, 0, 0, 0, -1, 0, 0, 0, -1};
    pack_str(&pk, "R");
    msgpack_pack_array(&pk, 9);
    for (int i = 0; i < 9; i++) msgpack_pack_double(&pk, R[i]);
    pack_str(&pk, "C");
    msgpack_pack_array(&pk, 3);
    for (int i = 0; i < 3; i++) msgpack_pack_double(&pk, C[i]);
    pack_str(&pk, "camera");
    msgpack_pack_map(&pk, 3);
    pack_str(&pk, "width"); msgpack_pack_int(&pk, W);
    pack_str(&pk, "height"); msgpack_pack_int(&pk, H);
    pack_str(&pk, "fov_deg"); msgpack_pack_double(&pk, 40.0);
    if (extra) { pack_str(&pk, "colour"); msgpack_pack_true(&pk); }
}

static void expect_error(void *sock, msgpack_sbuffer *sb, const char *word) {
    zmq_msg_t msg;
    msgpack_unpacked res;
    call(sock, sb, &msg, &res);
    const msgpack_object *ok = get(&res.data, "ok"), *err = get(&res.data, "error");
    if (!ok || ok->type != MSGPACK_OBJECT_BOOLEAN || ok->via.boolean) fail("a bad request got ok");
    if (get(&res.data, "image")) fail("a bad request got an image");
    if (!err || err->type != MSGPACK_OBJECT_STR) fail("an error reply without its text");
    char text[512];
    size_t n = err->via.str.size < sizeof text - 1 ? err->via.str.size : sizeof text - 1;
    memcpy(text, err->via.str.ptr, n);
    text[n] = 0;
    if (!strstr(text, word)) { fprintf(stderr, "error text: %s\n", text); fail("the error does not say what is wrong"); }
    printf("refused: %s\n", text);
    msgpack_unpacked_destroy(&res);
    zmq_msg_close(&msg);
}

int main(int argc, char **argv) {
    if (argc != 4) fail("usage: hil_client ENDPOINT OUT.pgm ALTITUDE_M");
    double alt = atof(argv[3]);
    void *ctx = zmq_ctx_new();
    void *sock = zmq_socket(ctx, ZMQ_REQ);
    int timeout_ms = 180000, linger = 0;
    zmq_setsockopt(sock, ZMQ_RCVTIMEO, &timeout_ms, sizeof timeout_ms);
    zmq_setsockopt(sock, ZMQ_LINGER, &linger, sizeof linger);
    if (zmq_connect(sock, argv[1]) != 0) fail("zmq_connect");

    msgpack_sbuffer sb;
    msgpack_sbuffer_init(&sb);
    msgpack_packer pk;
    msgpack_packer_init(&pk, &sb, msgpack_sbuffer_write);
    zmq_msg_t msg;
    msgpack_unpacked res;

    /* info: the ground under the landing site */
    msgpack_pack_map(&pk, 1);
    pack_str(&pk, "op"); pack_str(&pk, "info");
    call(sock, &sb, &msg, &res);
    if (!is_true(get(&res.data, "ok"))) fail("info failed");
    const msgpack_object *site = get(&res.data, "site");
    const msgpack_object *g = site ? get(site, "site_enu") : NULL;
    if (!g || g->type != MSGPACK_OBJECT_ARRAY || g->via.array.size != 3) fail("info: no site.site_enu");
    double ground[3];
    for (int i = 0; i < 3; i++) ground[i] = num(&g->via.array.ptr[i], "info: site.site_enu");
    msgpack_unpacked_destroy(&res);
    zmq_msg_close(&msg);

    /* a frame from alt metres straight above the site */
    double C[3] = {ground[0], ground[1], ground[2] + alt};
    render_request(&sb, C, 0);
    call(sock, &sb, &msg, &res);
    const msgpack_object *rep = &res.data;
    if (!is_true(get(rep, "ok"))) {
        const msgpack_object *e = get(rep, "error");
        if (e && e->type == MSGPACK_OBJECT_STR) fprintf(stderr, "%.*s\n", (int)e->via.str.size, e->via.str.ptr);
        fail("render failed");
    }
    if (num(get(rep, "request_id"), "request_id") != 7) fail("request_id not echoed");
    if (num(get(rep, "t"), "t") != 2.5) fail("t not echoed");
    if (fabs(num(get(rep, "altitude_m"), "altitude_m") - alt) > 1e-3) fail("altitude_m is not the requested one");
    const msgpack_object *q = get(rep, "q");
    if (!q || q->type != MSGPACK_OBJECT_ARRAY || q->via.array.size != 4
        || fabs(fabs(num(&q->via.array.ptr[1], "q")) - 1.0) > 1e-9) fail("q is not the nadir rotation [0, 1, 0, 0]");
    const unsigned char *img = (const unsigned char *)array(get(rep, "image"), "uint16", 2, "image: uint16 [49, 65]");
    const char *rng = array(get(rep, "range"), "float32", 4, "range: float32 [49, 65]");
    /* the centre pixel's ray is the optical axis, straight down: its range is the altitude */
    float centre;
    memcpy(&centre, rng + 4 * ((H / 2) * W + W / 2), 4);          /* little-endian host */
    if (!(fabs(centre - alt) < 0.05)) { fprintf(stderr, "centre range %f\n", centre); fail("centre range != altitude"); }
    int nonzero = 0, max = 0;
    FILE *f = fopen(argv[2], "wb");
    if (!f) fail("cannot write the PGM");
    fprintf(f, "P5\n%d %d\n65535\n", W, H);
    for (int i = 0; i < W * H; i++) {
        int v = img[2 * i] | (img[2 * i + 1] << 8);                 /* little-endian */
        nonzero += v > 0;
        max = v > max ? v : max;
        fputc(v >> 8, f);                                           /* PGM: big-endian */
        fputc(v & 255, f);
    }
    fclose(f);
    if (nonzero < W * H / 2 || max < 1000) fail("the image is dark");
    printf("centre_range=%.4f altitude=%.4f nonzero=%.3f\n", centre, alt, nonzero / (double)(W * H));
    msgpack_unpacked_destroy(&res);
    zmq_msg_close(&msg);

    /* bad requests: an error, never a picture */
    double below[3] = {ground[0], ground[1], ground[2] - 50.0};
    render_request(&sb, below, 0);
    expect_error(sock, &sb, "below the terrain");
    render_request(&sb, C, 1);
    expect_error(sock, &sb, "colour");

    msgpack_sbuffer_destroy(&sb);
    zmq_close(sock);
    zmq_ctx_term(ctx);
    return 0;
}
