/*
 * furrow.h: the C ABI of furrow's deployment API (the furrow-capi crate in capi/).
 *
 * Load a checkpoint written by `furrow train`, adapt it to a new field on a few labelled
 * images with the checkpoint's own recipe, predict the keypoints (VP, LL, LR) of new images
 * in their own pixels, and steer from them (heading error and lateral offset).
 *
 * Build:  cargo build --release -p furrow-capi
 *   dynamic: cc app.c -Iinclude -Ltarget/release -lfurrow_capi
 *   static:  cc app.c -Iinclude target/release/libfurrow_capi.a -lpthread -ldl -lm
 * C++ includes this header as is (the declarations are extern "C").
 *
 * Conventions:
 * - Every function that can fail returns a furrow_status; FURROW_OK is 0. On failure,
 *   furrow_last_error() describes it (file, line, value at fault). Out-parameters are written
 *   only on success.
 * - No Rust panic crosses the boundary: an internal failure returns FURROW_E_INTERNAL.
 * - Handles are opaque; free each with furrow_free (NULL is allowed). A handle may be used
 *   from any thread, but not by two threads at once: furrow_adapt, furrow_reset and the
 *   furrow_set_* functions need it to themselves; concurrent furrow_predict* calls on one
 *   handle are safe.
 * - Strings returned by the library stay valid until the next furrow call on the same thread.
 * - Pixel coordinates: x to the right, y down, the centre of the top-left pixel at (0, 0).
 */
#ifndef FURROW_H
#define FURROW_H

#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

#define FURROW_ABI_VERSION 1

typedef int32_t furrow_status;
enum {
    FURROW_OK = 0,
    FURROW_E_ARGUMENT = 1,   /* a NULL pointer, zero images, a bad option value */
    FURROW_E_IO = 2,         /* a file is missing or unreadable */
    FURROW_E_CHECKPOINT = 3, /* the checkpoint is corrupt, truncated or incompatible */
    FURROW_E_NO_RECIPE = 4,  /* a weights file without the deploy recipe (not from furrow train) */
    FURROW_E_IMAGE = 5,      /* an image cannot be decoded, is empty, or its buffer is wrong */
    FURROW_E_LABELS = 6,     /* a label with missing, malformed or out-of-range points */
    FURROW_E_NUMERIC = 7,    /* NaN/inf: an adaptation is refused, the base model is kept */
    FURROW_E_INTERNAL = 8    /* a bug in furrow, caught at the boundary */
};

/* Pixel layouts of furrow_image (8 bits per channel, rows top to bottom). */
enum {
    FURROW_RGB8 = 0,
    FURROW_BGR8 = 1, /* OpenCV's and ROS's bgr8 */
    FURROW_RGBA8 = 2,
    FURROW_BGRA8 = 3,
    FURROW_GRAY8 = 4
};

typedef struct furrow_model furrow_model;

/* An image in memory; the library copies what it needs during the call. */
typedef struct {
    const uint8_t *data;
    uint32_t width;
    uint32_t height;
    uint32_t stride; /* bytes from one row to the next; 0: width * bytes per pixel */
    int32_t format;  /* FURROW_RGB8, ... */
} furrow_image;

typedef struct {
    float x;
    float y;
} furrow_point;

/* A label: VP and a point of each row line (see docs/deploy.md), in the pixels of an image
 * of width x height; width = height = 0: the pixels of the image it labels. */
typedef struct {
    furrow_point vp;
    furrow_point ll;
    furrow_point lr;
    uint32_t width;
    uint32_t height;
} furrow_label;

typedef struct {
    float x;          /* in the input image's pixels */
    float y;
    float confidence; /* 0 (flat heatmap) to 1 (as peaked as a training target) */
} furrow_keypoint;

typedef struct {
    furrow_keypoint vp;
    furrow_keypoint ll;
    furrow_keypoint lr;
    float heading_rad; /* robot heading relative to the rows, + = pointing right of them */
    float pitch_rad;   /* camera pitch read from VP, + = down */
    float offset;      /* position between the rows in row spacings, -0.5 left row .. +0.5
                          right row, 0 midway; NaN where undefined */
    float offset_m;    /* offset * row spacing (metres); NaN without a row spacing */
    uint32_t width;    /* the input image's size */
    uint32_t height;
    int32_t resized;   /* 1: the image was resized to the model's input */
    int32_t adapted;   /* 1: an adapted model made it, 0: the base model */
} furrow_prediction;

typedef struct {
    uint32_t images;     /* images adapted on */
    uint32_t steps;      /* steps run */
    float loss_before;   /* mean KL loss on the adaptation images, base model */
    float loss_after;    /* the same, adapted model */
    float metric_before; /* mean keypoint L1 (heatmap pixels), base model */
    float metric_after;  /* the same, adapted model */
    float seconds;       /* time the adaptation took */
    uint32_t warnings;   /* count; the text: furrow_last_warnings() */
} furrow_adapt_report;

typedef struct {
    char method[16];       /* "maml++", "anil++", "maml", "non-maml" */
    uint32_t k;            /* images the recipe adapts on */
    uint32_t steps;        /* adaptation steps */
    uint32_t input_width;  /* model input */
    uint32_t input_height;
    uint32_t width;        /* encoder width */
    int32_t adapted;       /* 1 if predictions come from an adapted model */
} furrow_info;

/* The camera for steering: pinhole, on the robot's centre line, looking forward, no roll. */
typedef struct {
    float hfov_deg;      /* horizontal field of view (default 85) */
    float cx;            /* principal point in image pixels; negative: the image centre */
    float cy;
    float row_spacing_m; /* for offset_m (default 0.76); 0: not computed */
} furrow_camera;

/* The library's version, e.g. "0.1.0". */
const char *furrow_version(void);
/* The message of the last failed call on this thread ("" if none). */
const char *furrow_last_error(void);
/* The warnings of the last call on this thread, one per line ("" if none). */
const char *furrow_last_warnings(void);

/* Loads a checkpoint of `furrow train` (best.safetensors / last.safetensors). */
furrow_status furrow_load(const char *checkpoint_path, furrow_model **out);
void furrow_free(furrow_model *model);
furrow_status furrow_info_get(const furrow_model *model, furrow_info *out);
/* Runs the model's work on `threads` threads (default: all cores or RAYON_NUM_THREADS). */
furrow_status furrow_set_threads(furrow_model *model, uint32_t threads);
furrow_status furrow_set_camera(furrow_model *model, const furrow_camera *camera);

/* Adapts on n labelled images (n >= 1; fewer than the recipe's k warns). Starts from the base
 * weights each time. A bad image or label leaves the model as it was; FURROW_E_NUMERIC means
 * the adaptation diverged and the model is back on its base weights. report may be NULL. */
furrow_status furrow_adapt(furrow_model *model, const furrow_image *images,
                           const furrow_label *labels, size_t n, furrow_adapt_report *report);
/* The same from a folder with a labels.csv (image_name, vp, ll, lr[, image_width, image_height])
 * and the images it names. */
furrow_status furrow_adapt_dir(furrow_model *model, const char *labels_dir,
                               furrow_adapt_report *report);
/* Back to the base model. */
furrow_status furrow_reset(furrow_model *model);

furrow_status furrow_predict(const furrow_model *model, const furrow_image *image,
                             furrow_prediction *out);
/* n images, n predictions into out[0..n). */
furrow_status furrow_predict_batch(const furrow_model *model, const furrow_image *images,
                                   size_t n, furrow_prediction *out);
/* A JPEG or PNG file. */
furrow_status furrow_predict_file(const furrow_model *model, const char *path,
                                  furrow_prediction *out);

#ifdef __cplusplus
}
#endif

#endif /* FURROW_H */
