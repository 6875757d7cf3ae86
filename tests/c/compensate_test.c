/* Reads raw samples from stdin, one per line as "ax_g ay_g az_g gx_dps gy_dps gz_dps", compensates each with
 * the header `ratectl export --format c-header` wrote (found on the include path as ratectl_calibration.h),
 * and prints "ax ay az gx gy gz" compensated, with every digit a double has. Used by
 * tests/tests/export_apply.rs to compare the C compensation with ratectl's ErrorModel. */
#include <stdio.h>

#include "ratectl_calibration.h"

int main(void)
{
    double a[3], g[3], fa[3], fg[3];
    int n = 0;
    while (scanf("%lf %lf %lf %lf %lf %lf", &a[0], &a[1], &a[2], &g[0], &g[1], &g[2]) == 6) {
        ratectl_compensate(&RATECTL_CALIBRATION, a, g, fa, fg);
        printf("%.17g %.17g %.17g %.17g %.17g %.17g\n", fa[0], fa[1], fa[2], fg[0], fg[1], fg[2]);
        n++;
    }
    if (!feof(stdin)) {
        fprintf(stderr, "compensate_test: input line %d is not six numbers\n", n + 1);
        return 1;
    }
    return 0;
}
