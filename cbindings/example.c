/*
 * example.c: repair a masked gap in a real take through libmab and print the bone-length
 * report.
 *
 *   example TAKE.amc|TAKE.bvh [BONE [FIRST LAST]]
 *
 * Loads the embedded default model (when this build has none: the model file named by
 * $MAB_MODEL if set, else it says so and uses the spline filler), reads the take, marks BONE
 * (default: the left upper arm) occluded over frames FIRST..LAST (default 100..159), repairs
 * it, and prints per bone how far the filled
 * bone lengths departed from the take's own. Every handle and buffer is freed: the Makefile
 * runs this under valgrind and expects no errors and no leaks.
 */
#include "mab.h"

#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#define ERR_LEN 512

static int fail(const char *what, mab_status status, const char *message) {
    fprintf(stderr, "example: %s failed: %s: %s\n", what, mab_status_name(status), message);
    return 1;
}

/* The index of the first joint whose name is one of `names`, or -1. */
static long find_joint(const mab_skeleton *skeleton, size_t joints, const char *const *names,
                       size_t count) {
    char name[128];
    for (size_t j = 0; j < joints; j++) {
        if (mab_skeleton_joint_name(skeleton, j, name, sizeof name, NULL, NULL, 0) != MAB_STATUS_OK) {
            continue;
        }
        for (size_t k = 0; k < count; k++) {
            if (strcmp(name, names[k]) == 0) {
                return (long)j;
            }
        }
    }
    return -1;
}

int main(int argc, char **argv) {
    if (argc < 2) {
        fprintf(stderr, "usage: example TAKE.amc|TAKE.bvh [BONE [FIRST LAST]]\n");
        return 2;
    }
    if (mab_abi_version() != MAB_ABI_VERSION) {
        fprintf(stderr, "example: libmab has ABI %u, this program was built for %u\n",
                (unsigned)mab_abi_version(), (unsigned)MAB_ABI_VERSION);
        return 1;
    }
    printf("libmab %s (ABI %u)\n", mab_version(), (unsigned)mab_abi_version());

    char err[ERR_LEN] = {0};
    int rc = 1;
    mab_model *model = NULL;
    mab_motion *motion = NULL;
    mab_skeleton *skeleton = NULL;
    mab_repair_result *result = NULL;
    float *rotations = NULL, *translations = NULL;
    uint8_t *mask = NULL;

    mab_repair_options options;
    mab_repair_options_default(&options);
    mab_status s = mab_model_load_default(&model, err, sizeof err);
    if (s == MAB_STATUS_OK) {
        mab_model_info info;
        mab_model_get_info(model, &info, NULL, 0);
        printf("default model: %zu joints, window %zu, %.0f fps\n", info.joints, info.window, info.fps);
        options.fill.method = MAB_METHOD_MAB;
    } else if (s == MAB_STATUS_NO_DEFAULT_MODEL && getenv("MAB_MODEL") != NULL) {
        printf("no default model in this build; loading %s\n", getenv("MAB_MODEL"));
        s = mab_model_load_file(getenv("MAB_MODEL"), &model, err, sizeof err);
        if (s != MAB_STATUS_OK) {
            return fail("mab_model_load_file", s, err);
        }
        options.fill.method = MAB_METHOD_MAB;
    } else if (s == MAB_STATUS_NO_DEFAULT_MODEL) {
        printf("no default model in this build (%s); using the spline filler\n", err);
        options.fill.method = MAB_METHOD_SPLINE;
    } else {
        return fail("mab_model_load_default", s, err);
    }

    s = mab_motion_read(argv[1], NULL, &motion, err, sizeof err);
    if (s != MAB_STATUS_OK) {
        rc = fail("mab_motion_read", s, err);
        goto done;
    }
    mab_motion_info info;
    mab_motion_get_info(motion, &info, NULL, 0);
    printf("%s: %zu frames at %.0f fps, %zu joints\n", argv[1], info.frames, info.fps, info.joints);
    options.fill.fps = info.fps;
    mab_motion_skeleton(motion, &skeleton, NULL, 0);

    const char *arm[] = {"lhumerus", "LeftArm", "LeftShoulder"};
    const char *wanted[] = {argc > 2 ? argv[2] : ""};
    long bone = argc > 2 ? find_joint(skeleton, info.joints, wanted, 1)
                         : find_joint(skeleton, info.joints, arm, 3);
    size_t first = argc > 4 ? (size_t)strtoul(argv[3], NULL, 10) : 100;
    size_t last = argc > 4 ? (size_t)strtoul(argv[4], NULL, 10) : 159;
    if (bone < 0 || first > last || last >= info.frames) {
        fprintf(stderr, "example: no such bone or frame range in this take\n");
        goto done;
    }

    size_t nrot = info.frames * info.joints * 4, ntr = info.frames * 3, nmask = info.frames * info.joints;
    rotations = malloc(nrot * sizeof *rotations);
    translations = malloc(ntr * sizeof *translations);
    mask = malloc(nmask);
    if (!rotations || !translations || !mask) {
        fprintf(stderr, "example: out of memory\n");
        goto done;
    }
    s = mab_motion_pose_arrays(motion, rotations, nrot, translations, ntr, err, sizeof err);
    if (s != MAB_STATUS_OK) {
        rc = fail("mab_motion_pose_arrays", s, err);
        goto done;
    }
    memset(mask, 1, nmask);
    for (size_t f = first; f <= last; f++) {
        mask[f * info.joints + (size_t)bone] = 0;
    }
    char bone_name[128];
    mab_skeleton_joint_name(skeleton, (size_t)bone, bone_name, sizeof bone_name, NULL, NULL, 0);
    printf("masked %s over frames %zu..%zu\n", bone_name, first, last);

    s = mab_repair(model, skeleton, rotations, nrot, translations, ntr, mask, nmask, info.frames,
                   NULL, 0, &options, &result, err, sizeof err);
    if (s != MAB_STATUS_OK) {
        rc = fail("mab_repair", s, err);
        goto done;
    }
    mab_repair_counts counts;
    mab_repair_result_counts(result, &counts, NULL, 0);
    printf("repaired: %zu rotations rewritten, %zu samples filled\n", counts.changed, counts.filled);
    printf("%-18s %7s %10s %9s %9s %8s %8s\n", "bone", "frames", "length mm", "mean mm", "max mm",
           "mean %", "max %");
    for (size_t i = 0; i < counts.bones; i++) {
        mab_bone_report b;
        char name[128];
        mab_repair_result_bone(result, i, &b, NULL, 0);
        mab_repair_result_bone_name(result, i, name, sizeof name, NULL, NULL, 0);
        printf("%-18s %7zu %10.1f %9.2f %9.2f %8.2f %8.2f\n", name, b.frames_filled,
               b.reference_mm, b.mean_mm, b.max_mm, b.mean_percent, b.max_percent);
    }
    for (size_t i = 0; i < counts.unmapped; i++) {
        char name[128];
        mab_repair_result_unmapped_name(result, i, name, sizeof name, NULL, NULL, 0);
        printf("unmapped (left as it was): %s\n", name);
    }
    rc = 0;

done:
    free(rotations);
    free(translations);
    free(mask);
    mab_repair_result_free(result);
    mab_skeleton_free(skeleton);
    mab_motion_free(motion);
    mab_model_free(model);
    return rc;
}
