/*
 * embed.c: furrow from C. Loads a checkpoint, adapts it on a folder of labelled images,
 * predicts image files and an image in memory, and steers from the keypoints.
 *
 *   cargo build --release -p furrow-capi
 *   cc -std=c99 -Wall -Wextra -Iinclude examples/c/embed.c target/release/libfurrow_capi.a \
 *      -lpthread -ldl -lm -o embed
 *   ./embed runs/quick/maml++/best.safetensors field-7/labels field-7/frame-0042.jpg ...
 *
 * Every call returns a status; on failure furrow_last_error() says why. Exit status: 0 on
 * success, 1 when a call fails (after printing its status and message).
 */
#include "furrow.h"

#include <math.h>
#include <stdio.h>
#include <stdlib.h>

static const char *status_name(furrow_status s) {
    switch (s) {
    case FURROW_OK: return "FURROW_OK";
    case FURROW_E_ARGUMENT: return "FURROW_E_ARGUMENT";
    case FURROW_E_IO: return "FURROW_E_IO";
    case FURROW_E_CHECKPOINT: return "FURROW_E_CHECKPOINT";
    case FURROW_E_NO_RECIPE: return "FURROW_E_NO_RECIPE";
    case FURROW_E_IMAGE: return "FURROW_E_IMAGE";
    case FURROW_E_LABELS: return "FURROW_E_LABELS";
    case FURROW_E_NUMERIC: return "FURROW_E_NUMERIC";
    case FURROW_E_INTERNAL: return "FURROW_E_INTERNAL";
    default: return "unknown status";
    }
}

/* Prints a failed call's status and message; returns 1 if it failed. */
static int failed(const char *what, furrow_status s) {
    if (s == FURROW_OK) return 0;
    printf("%s failed: %s (%d): %s\n", what, status_name(s), (int)s, furrow_last_error());
    return 1;
}

static void print_prediction(const char *name, const furrow_prediction *p) {
    printf("%s: %ux%u%s%s\n", name, p->width, p->height, p->resized ? " (resized)" : "",
           p->adapted ? " adapted" : " base");
    printf("  VP (%.1f, %.1f) conf %.2f  LL (%.1f, %.1f) conf %.2f  LR (%.1f, %.1f) conf %.2f\n",
           p->vp.x, p->vp.y, p->vp.confidence, p->ll.x, p->ll.y, p->ll.confidence, p->lr.x,
           p->lr.y, p->lr.confidence);
    printf("  heading %+.1f deg  pitch %+.1f deg", p->heading_rad * 57.29578f,
           p->pitch_rad * 57.29578f);
    if (isnan(p->offset))
        printf("  offset undefined\n");
    else
        printf("  offset %+.3f rows (%+.3f m)\n", p->offset, p->offset_m);
    /* A steering command: turn against the heading error and the offset. */
    printf("  steer %s\n", p->heading_rad + 0.5f * (isnan(p->offset) ? 0.0f : p->offset) > 0
                               ? "left" : "right");
}

int main(int argc, char **argv) {
    if (argc < 3) {
        fprintf(stderr, "usage: %s CHECKPOINT LABELS_DIR [IMAGE...]\n", argv[0]);
        return 2;
    }
    printf("furrow %s (ABI %d)\n", furrow_version(), FURROW_ABI_VERSION);

    /* Errors are values: a missing file is a status and a message, never a crash. */
    furrow_model *none = NULL;
    furrow_status s = furrow_load("no-such-checkpoint.safetensors", &none);
    printf("load of a missing file: %s: %s\n", status_name(s), furrow_last_error());

    furrow_model *model = NULL;
    if (failed("furrow_load", furrow_load(argv[1], &model))) return 1;
    furrow_info info;
    if (failed("furrow_info_get", furrow_info_get(model, &info))) return 1;
    printf("loaded %s: input %ux%u, width %u, adapts on k = %u images in %u steps\n",
           info.method, info.input_width, info.input_height, info.width, info.k, info.steps);

    furrow_camera cam = {85.0f, -1.0f, -1.0f, 0.76f}; /* hfov, centre, 30-inch rows */
    if (failed("furrow_set_camera", furrow_set_camera(model, &cam))) return 1;
    if (failed("furrow_set_threads", furrow_set_threads(model, 2))) return 1;

    /* An image in memory, as a ROS node has it: bgr8, rows of width * 3 bytes. A NULL buffer
     * is refused with a message. */
    uint32_t w = info.input_width, h = info.input_height;
    uint8_t *pixels = malloc((size_t)w * h * 3);
    if (!pixels) return 1;
    for (uint32_t y = 0; y < h; y++)
        for (uint32_t x = 0; x < w; x++) {
            uint8_t *px = pixels + ((size_t)y * w + x) * 3;
            px[0] = (uint8_t)(40 + y * 80 / h); /* B */
            px[1] = (uint8_t)(60 + y * 120 / h); /* G */
            px[2] = (uint8_t)(50 + x * 60 / w); /* R */
        }
    furrow_image bad = {NULL, w, h, 0, FURROW_BGR8};
    furrow_prediction p;
    s = furrow_predict(model, &bad, &p);
    printf("predict of a NULL buffer: %s: %s\n", status_name(s), furrow_last_error());
    furrow_image frame = {pixels, w, h, 0, FURROW_BGR8};
    if (failed("furrow_predict", furrow_predict(model, &frame, &p))) return 1;
    print_prediction("in-memory frame", &p);

    /* Adapt on the labelled images (labels.csv with image_name, vp, ll, lr). */
    furrow_adapt_report r;
    if (failed("furrow_adapt_dir", furrow_adapt_dir(model, argv[2], &r))) return 1;
    printf("adapted on %u images in %u steps: loss %.4f -> %.4f, metric %.2f -> %.2f\n", r.images,
           r.steps, r.loss_before, r.loss_after, r.metric_before, r.metric_after);
    if (r.warnings) printf("warnings:\n%s\n", furrow_last_warnings());

    for (int i = 3; i < argc; i++) {
        if (failed(argv[i], furrow_predict_file(model, argv[i], &p))) {
            furrow_free(model);
            free(pixels);
            return 1;
        }
        print_prediction(argv[i], &p);
    }

    if (failed("furrow_reset", furrow_reset(model))) return 1;
    if (failed("furrow_info_get", furrow_info_get(model, &info))) return 1;
    printf("after reset: adapted = %d\n", info.adapted);
    furrow_free(model);
    free(pixels);
    printf("done\n");
    return 0;
}
