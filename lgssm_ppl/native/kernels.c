/* Fused CPU kernels for lgssm_ppl.kalman (the filter) and lgssm_ppl.dynamics (the MPC's
 * mean rollout), compiled on first use by lgssm_ppl.native.
 *
 * Plain C99 with no Python or torch headers: the functions take raw pointers and element
 * strides and are called through ctypes, so the build needs only a C compiler. The
 * gru_filtered log-marginal and its adjoint (gru_filter_body.h) are double only.
 */
#include <math.h>
#include <stddef.h>

#define KF_MAX 32
#define KF_LOG_2PI 1.8378770664093453

long kf_max_dim(void) { return KF_MAX; }

#define REAL float
#define FN kf_forward_f32
#include "kf_body.h"
#undef FN
#define FN gru_rollout_f32
#include "rollout_body.h"
#undef REAL
#undef FN

#define REAL double
#define FN kf_forward_f64
#include "kf_body.h"
#undef FN
#define FN gru_rollout_f64
#include "rollout_body.h"
#undef REAL
#undef FN

#include "gru_filter_body.h"
