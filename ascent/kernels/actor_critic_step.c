/* One actor-critic loss gradient for a Categorical or diagonal-Gaussian policy, forward and
 * backward in one call.
 *
 * The same arithmetic as ascent/stacked.py (the two MLPs as one stacked network) followed by the
 * closed-form Categorical head and losses of ascent/distributions.py and ascent/losses.py: on a
 * CPU, one minibatch of a 2x64 actor-critic costs more in per-op dispatch (about 60 tensor ops of
 * 1-5 us each) than in arithmetic, so here the matmuls go straight to BLAS and everything between
 * them is one loop. ascent/kernels/__init__.py compiles this file and tests/test_kernels.py holds
 * it equal to the tensor code it replaces.
 *
 * Layout (all float32, row-major, contiguous): hidden layer l has weights [2][H_l][H_{l-1}] and
 * biases [2][H_l], row 0 the actor's and row 1 the critic's (H_0 = D, the observation width);
 * the actor's output layer is Wa [A][H_L], ba [A]; the critic's wc [H_L], bc [1]. Gradients have
 * the same layout and are accumulated into (+=), as backward() does.
 */
#define _USE_MATH_DEFINES
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

/* Fortran BLAS sgemm_ (column-major), taken from the BLAS torch itself links; NULL: loops below. */
typedef void (*sgemm_fn)(const char *, const char *, const int *, const int *, const int *, const float *,
                         const float *, const int *, const float *, const int *, const float *, float *,
                         const int *);

/* tanh as the rational function Eigen and XLA use (odd degree-13 numerator, even degree-6
 * denominator, input clamped to +-7.9988 where it rounds to +-1): a few float ulps from tanhf,
 * branch-free, so the compiler vectorises the loops that call it, given -fno-trapping-math (without
 * it gcc will not compute the division for a lane the clamp discards, and keeps the loops scalar).
 * libm's tanhf is a scalar call costing about as much as the whole rest of the step. */
static inline float fast_tanh(float x) {
    const float c = 7.99881172180175781f;
    const float xc = x < -c ? -c : x > c ? c : x;
    const float x2 = xc * xc;
    float p = -2.76076847742355e-16f;
    p = p * x2 + 2.00018790482477e-13f;
    p = p * x2 + -8.60467152213735e-11f;
    p = p * x2 + 5.12229709037114e-08f;
    p = p * x2 + 1.48572235717979e-05f;
    p = p * x2 + 6.37261928875436e-04f;
    p = p * x2 + 4.89352455891786e-03f;
    p = p * xc;
    float q = 1.19825839466702e-06f;
    q = q * x2 + 1.18534705686654e-04f;
    q = q * x2 + 2.26843463243900e-03f;
    q = q * x2 + 4.89352518554385e-03f;
    const float t = p / q;
    /* below 4e-4 the rational form loses relative precision; tanh(x) = x there to float precision */
    return (x < 0.0004f && x > -0.0004f) ? x : t;
}

/* Row-major C[M][N] = alpha op(A)[M][K] op(B)[K][N] + beta C. A row-major matrix is its own
 * transpose in column-major order, so C^T = op(B)^T op(A)^T is one column-major call with the
 * operands swapped and the transpose flags unchanged. */
static void gemm(sgemm_fn sgemm, int ta, int tb, int M, int N, int K, float alpha, const float *A, int lda,
                 const float *B, int ldb, float beta, float *C, int ldc) {
    if (M == 0 || N == 0) return;
    if (sgemm) {
        const char ca = ta ? 'T' : 'N', cb = tb ? 'T' : 'N';
        sgemm(&cb, &ca, &N, &M, &K, &alpha, B, &ldb, A, &lda, &beta, C, &ldc);
        return;
    }
    for (int i = 0; i < M; i++) {
        float *c = C + (size_t)i * ldc;
        for (int j = 0; j < N; j++) c[j] = beta == 0.0f ? 0.0f : beta * c[j];
        for (int k = 0; k < K; k++) {
            const float a = alpha * (ta ? A[(size_t)k * lda + i] : A[(size_t)i * lda + k]);
            if (tb) {
                for (int j = 0; j < N; j++) c[j] += a * B[(size_t)j * ldb + k];
            } else {
                const float *b = B + (size_t)k * ldb;
                for (int j = 0; j < N; j++) c[j] += a * b[j];
            }
        }
    }
}

/* activation codes: step_args / sample_args carry 0 (tanh) or 1 (ReLU); an output layer has none */
enum { ACT_TANH = 0, ACT_RELU = 1, ACT_NONE = 2 };

/* One linear layer and its activation on a batch: out[B][n_out] = act(in[B][n_in] W^T + b), W
 * row-major [n_out][n_in] as nn.Linear keeps it. Every layer of both kernels goes through here. */
static void linear(sgemm_fn sgemm, int B, int n_in, int n_out, const float *in, const float *W, const float *b,
                   int act, float *out) {
    gemm(sgemm, 0, 1, B, n_out, n_in, 1.0f, in, n_in, W, n_in, 0.0f, out, n_out);
    for (int i = 0; i < B; i++) {
        float *row = out + (size_t)i * n_out;
        if (act == ACT_TANH)
            for (int j = 0; j < n_out; j++) row[j] = fast_tanh(row[j] + b[j]);
        else if (act == ACT_RELU)
            for (int j = 0; j < n_out; j++) { const float z = row[j] + b[j]; row[j] = z > 0.0f ? z : 0.0f; }
        else
            for (int j = 0; j < n_out; j++) row[j] += b[j];
    }
}

/* log sum_j exp(l_j), shifted by the row's maximum: the Categorical's normaliser */
static float log_sum_exp(const float *l, int A) {
    float m = l[0];
    for (int j = 1; j < A; j++) m = l[j] > m ? l[j] : m;
    double s = 0.0;
    for (int j = 0; j < A; j++) s += exp((double)(l[j] - m));
    return m + (float)log(s);
}

/* Everything one call needs; ascent/kernels/__init__.py fills the same struct with ctypes. */
typedef struct {
    sgemm_fn sgemm;
    int32_t batch, obs_dim, num_layers, num_actions, activation; /* activation: 0 tanh, 1 relu */
    int32_t policy_loss;                                         /* 0 -mean(logp A), 1 PPO clipped */
    int32_t normalize_advantages;
    const int32_t *widths;                                       /* [num_layers] hidden widths */
    const float *const *weights;                                 /* [num_layers] stacked [2][H][H_in] */
    const float *const *biases;                                  /* [num_layers] stacked [2][H] */
    float *const *grad_weights;
    float *const *grad_biases;
    const float *actor_w, *actor_b, *critic_w, *critic_b;
    float *grad_actor_w, *grad_actor_b, *grad_critic_w, *grad_critic_b;
    const float *obs;        /* [B][D] */
    const int64_t *actions;  /* [B] */
    const float *old_log_probs, *advantages, *returns, *old_values; /* [B] */
    float clip, clip_vf, vf_coef, ent_coef;
    float *metrics; /* out: policy loss, value loss, mean entropy, approx KL, clip fraction,
                       explained variance (estimate = 1 only) */
    /* estimate = 1 (A2C): advantages, returns and old values come from this call's own forward
     * pass instead of the arrays above. The batch is a [T][N] rollout (B = T N, time-major) and
     * obs holds B + extra rows: the B observations acted on, then the N that followed the last
     * step, then the final observation of every episode that ended, in (t, i) order. GAE is
     * ascent_gae's arithmetic, returns = advantages + V(s) in float32 as the tensor code adds. */
    int32_t estimate, T, N, extra;
    const float *rewards;
    const uint8_t *terminated, *dones;
    double gamma, lam;
    float *out_values, *out_advantages, *out_returns; /* [B] each */
    /* head = 1: a diagonal Gaussian N(mean, exp(log_std)^2) over num_actions dimensions, the mean
     * the actor's output and log_std one state-independent vector; box_actions [B][A] replace
     * actions. head = 2: one Bernoulli per bit (MultiBinary), the actor's outputs their logits and
     * box_actions [B][A] the bits as 0.0 / 1.0. head = 0: Categorical logits. */
    int32_t head;
    const float *box_actions, *log_std;
    float *grad_log_std;
    /* masked = 1 (Categorical): the last num_actions columns of each observation are the action
     * mask; a logit whose entry is not above 0.5 is MASKED_LOGIT, as ascent.distributions.masked_logits */
    int32_t masked;
    /* head = 0: the logits are num_parts Categoricals' side by side, of part_sizes[k] actions each
     * (summing to num_actions), and actions is [B][num_parts]: a MultiDiscrete policy, whose
     * log-prob and entropy are the sums over parts (ascent.distributions.MultiCategorical); one
     * part is a Categorical. */
    int32_t num_parts;
    const int32_t *part_sizes;
} step_args;

#define MASKED_LOGIT -1e8f

/* masked_logits on rows of logits [B][A], the mask the last A columns of obs [B][D] */
static void mask_logits(int B, int D, int A, const float *obs, float *logits) {
    for (int i = 0; i < B; i++) {
        const float *m = obs + (size_t)i * D + (D - A);
        for (int j = 0; j < A; j++)
            if (!(m[j] > 0.5f)) logits[(size_t)i * A + j] = MASKED_LOGIT;
    }
}

static void gae_from_values(int T, int N, const float *rewards, const float *values, const float *next_values,
                            const uint8_t *terminated, const uint8_t *dones, double gamma, double lam, float *out);

/* 0: done; 1: out of memory; 2: an action outside [0, part size); 3 (estimate = 1): extra is not
 * N plus the number of episode ends. */
int ascent_actor_critic_step(const step_args *a) {
    const int B = a->batch, D = a->obs_dim, L = a->num_layers, A = a->num_actions, K = a->num_parts;
    const int HL = a->widths[L - 1];
    /* rows of the forward pass: the batch, and with estimate = 1 the rows only V is needed on */
    const int R = a->estimate ? B + a->extra : B;
    int Hmax = D;
    size_t hidden_size = 0;
    for (int l = 0; l < L; l++) {
        if (a->widths[l] > Hmax) Hmax = a->widths[l];
        hidden_size += (size_t)2 * R * a->widths[l];
    }
    /* activations of every hidden layer, then the head's and the backward pass's scratch */
    float *mem = malloc(sizeof(float) * (hidden_size + (size_t)4 * B * Hmax + (size_t)2 * R * A + 2 * (size_t)R
                                         + 3 * (size_t)B + (size_t)A + 2 * (size_t)K));
    if (!mem) return 1;
    float **hidden = malloc(sizeof(float *) * L);
    if (!hidden) { free(mem); return 1; }
    float *p = mem;
    for (int l = 0; l < L; l++) { hidden[l] = p; p += (size_t)2 * R * a->widths[l]; }
    float *g_h = p; p += (size_t)2 * B * Hmax;
    float *g_prev = p; p += (size_t)2 * B * Hmax;
    float *logits = p; p += (size_t)R * A;
    float *g_logits = p; p += (size_t)R * A;
    float *value = p; p += R;
    float *next_value = p; p += R;
    float *g_value = p; p += B;
    float *adv = p; p += B;
    float *raw_adv = p; p += B;
    float *inv_std = p; p += A;  /* [A], the Gaussian head's 1 / sigma */
    float *part_lse = p; p += K;  /* [K], one sample's log-sum-exp and entropy of each part */
    float *part_ent = p;

    /* forward: z = h W^T + b, h = act(z), for the actor (k = 0) and the critic (k = 1) */
    for (int l = 0; l < L; l++) {
        const int H = a->widths[l], Hin = l ? a->widths[l - 1] : D;
        for (int k = 0; k < 2; k++) {
            const float *in = l ? hidden[l - 1] + (size_t)k * R * Hin : a->obs;
            float *h = hidden[l] + (size_t)k * R * H;
            linear(a->sgemm, R, Hin, H, in, a->weights[l] + (size_t)k * H * Hin, a->biases[l] + (size_t)k * H,
                   a->activation, h);
        }
    }
    const float *top_actor = hidden[L - 1], *top_critic = hidden[L - 1] + (size_t)R * HL;
    linear(a->sgemm, B, HL, A, top_actor, a->actor_w, a->actor_b, ACT_NONE, logits);
    if (a->masked) mask_logits(B, D, A, a->obs, logits);
    for (int i = 0; i < R; i++) {
        double v = a->critic_b[0];
        for (int j = 0; j < HL; j++) v += (double)top_critic[(size_t)i * HL + j] * a->critic_w[j];
        value[i] = (float)v;
    }

    const float *advantages = a->advantages, *returns = a->returns, *old_values = a->old_values;
    if (a->estimate) {
        /* V of what followed step k = t N + i: the next step's row k + N (for t = T - 1 the
         * bootstrap rows, which follow the batch), or where the episode ended its final row */
        const int N = a->N;
        int final_row = B + N;
        for (int k = 0; k < B; k++) next_value[k] = value[a->dones[k] ? final_row++ : k + N];
        if (final_row != R) { free(hidden); free(mem); return 3; }
        gae_from_values(a->T, N, a->rewards, value, next_value, a->terminated, a->dones, a->gamma, a->lam,
                        raw_adv);
        double sum_r = 0.0, sum_e = 0.0;
        for (int k = 0; k < B; k++) {
            a->out_values[k] = value[k];
            a->out_advantages[k] = raw_adv[k];
            a->out_returns[k] = raw_adv[k] + value[k];
            sum_r += a->out_returns[k];
            sum_e += (double)a->out_returns[k] - value[k];
        }
        /* explained variance 1 - Var[returns - V] / Var[returns], in double */
        double var_r = 0.0, var_e = 0.0;
        for (int k = 0; k < B; k++) {
            const double dr = a->out_returns[k] - sum_r / B, de = ((double)a->out_returns[k] - value[k]) - sum_e / B;
            var_r += dr * dr;
            var_e += de * de;
        }
        a->metrics[5] = var_r == 0.0 ? NAN : (float)(1.0 - var_e / var_r);
        advantages = raw_adv;
        returns = a->out_returns;
        old_values = a->out_values;
    }

    /* advantages, standardised over this minibatch as ascent.algos.common.normalize does */
    double mean = 0.0, var = 0.0;
    for (int i = 0; i < B; i++) mean += advantages[i];
    mean /= B;
    for (int i = 0; i < B; i++) { const double d = advantages[i] - mean; var += d * d; }
    const double scale = !a->normalize_advantages ? 1.0 : B < 2 ? 1.0 : 1.0 / (sqrt(var / (B - 1)) + 1e-8);
    for (int i = 0; i < B; i++)
        adv[i] = a->normalize_advantages ? (float)((advantages[i] - mean) * scale) : advantages[i];

    /* the head and losses, per sample: the closed forms of ascent/distributions.py and losses.py */
    double sum_pg = 0.0, sum_vf = 0.0, sum_ent = 0.0, sum_kl = 0.0, sum_clipped = 0.0;
    const float inv_b = 1.0f / (float)B, g_ent = -a->ent_coef / (float)B;
    const int gaussian = a->head == 1, bernoulli = a->head == 2;
    /* Gaussian: 1/sigma = exp(-log_std) as the tensor code takes it, and the entropy, the same
     * for every state: sum_j (1/2 + log(2 pi)/2 + log_std_j) */
    float gauss_entropy = 0.0f;
    const float half_log_2pi = 0.5f * (float)log(2.0 * M_PI);
    if (gaussian)
        for (int j = 0; j < A; j++) {
            inv_std[j] = expf(-a->log_std[j]);
            gauss_entropy += 0.5f + half_log_2pi + a->log_std[j];
        }
    for (int i = 0; i < B; i++) {
        const float *l_i = logits + (size_t)i * A;
        float *g_i = g_logits + (size_t)i * A;
        float entropy = 0.0f, log_prob = 0.0f;
        if (gaussian) {
            const float *x_i = a->box_actions + (size_t)i * A;
            for (int j = 0; j < A; j++) {
                const float z = (x_i[j] - l_i[j]) * inv_std[j];
                g_i[j] = z;  /* the standardised action, for now */
                log_prob += -0.5f * z * z - a->log_std[j] - half_log_2pi;
            }
            entropy = gauss_entropy;
        } else if (bernoulli) {
            /* one Bernoulli(sigmoid(l_j)) per bit: log p = -softplus(-l) - (1 - b) l, and
             * H = softplus(l) - l sigmoid(l), as binary_cross_entropy_with_logits gives them */
            const float *x_i = a->box_actions + (size_t)i * A;
            for (int j = 0; j < A; j++) {
                const float l = l_i[j], tail = log1pf(expf(-fabsf(l)));
                const float p = 1.0f / (1.0f + expf(-l));
                log_prob += -((l < 0.0f ? -l : 0.0f) + tail) - (1.0f - x_i[j]) * l;
                entropy += ((l > 0.0f ? l : 0.0f) + tail) - l * p;
                g_i[j] = p;  /* the probabilities, for now */
            }
        } else {
            for (int k = 0, off = 0; k < K; off += a->part_sizes[k], k++) {
                const int n = a->part_sizes[k];
                const float lse = log_sum_exp(l_i + off, n);
                const int64_t act = a->actions[(size_t)i * K + k];
                if (act < 0 || act >= n) { free(hidden); free(mem); return 2; }
                float ent = 0.0f;
                for (int j = 0; j < n; j++) {
                    const float logp_j = l_i[off + j] - lse;
                    const float p_j = expf(logp_j);
                    g_i[off + j] = p_j;  /* the probabilities, for now */
                    ent -= p_j * logp_j;
                }
                log_prob += l_i[off + act] - lse;
                entropy += ent;
                part_lse[k] = lse;
                part_ent[k] = ent;
            }
        }
        float g_log_prob;
        if (a->policy_loss == 1) {
            const float log_ratio = log_prob - a->old_log_probs[i];
            const float ratio = expf(log_ratio);
            const float lo = 1.0f - a->clip, hi = 1.0f + a->clip;
            const float clipped_ratio = ratio < lo ? lo : ratio > hi ? hi : ratio;
            const float unclipped = ratio * adv[i], clipped = clipped_ratio * adv[i];
            /* the min passes r A on where it takes the unclipped term (or the two are equal) */
            const int live = unclipped <= clipped || clipped_ratio == ratio;
            g_log_prob = live ? unclipped * -inv_b : 0.0f;
            sum_pg -= unclipped < clipped ? unclipped : clipped;
            sum_kl += (ratio - 1.0f) - log_ratio;
            sum_clipped += fabsf(ratio - 1.0f) > a->clip;
        } else {
            g_log_prob = -adv[i] * inv_b;
            sum_pg -= log_prob * adv[i];
        }
        sum_ent += entropy;
        if (gaussian) {
            /* d log p / d mean_j = z_j / sigma_j; d log p / d log_std_j = z_j^2 - 1 */
            for (int j = 0; j < A; j++) {
                const float z = g_i[j];
                a->grad_log_std[j] += g_log_prob * (z * z - 1.0f);
                g_i[j] = g_log_prob * z * inv_std[j];
            }
        } else if (bernoulli) {
            /* d log p / d l_j = b_j - p_j; d H / d l_j = -l_j p_j (1 - p_j) */
            const float *x_i = a->box_actions + (size_t)i * A;
            for (int j = 0; j < A; j++) {
                const float p = g_i[j];
                float g = g_log_prob * (x_i[j] - p);
                if (g_ent != 0.0f) g += g_ent * -l_i[j] * p * (1.0f - p);
                g_i[j] = g;
            }
        } else {
            /* per part: d log p_a / d l_j = [j = a] - p_j; d H / d l_j = -p_j (log p_j + H_part) */
            for (int k = 0, off = 0; k < K; off += a->part_sizes[k], k++) {
                const int64_t act = a->actions[(size_t)i * K + k];
                for (int j = 0; j < a->part_sizes[k]; j++) {
                    const float p_j = g_i[off + j];
                    float g = g_log_prob * ((j == act) - p_j);
                    if (g_ent != 0.0f) g += g_ent * -p_j * ((l_i[off + j] - part_lse[k]) + part_ent[k]);
                    /* a masked logit is a constant: no gradient reaches the network's output there */
                    g_i[off + j] = a->masked && !(a->obs[(size_t)i * D + (D - A) + off + j] > 0.5f) ? 0.0f : g;
                }
            }
        }
        /* value loss: squared error, or PPO's pessimistic clipped variant */
        const float err = value[i] - returns[i];
        float g_v;
        if (a->clip_vf > 0.0f) {
            const float delta = value[i] - old_values[i];
            const float d = delta < -a->clip_vf ? -a->clip_vf : delta > a->clip_vf ? a->clip_vf : delta;
            const float err_clipped = old_values[i] + d - returns[i];
            const float sq = err * err, sq_clipped = err_clipped * err_clipped;
            const float g_clipped = fabsf(delta) <= a->clip_vf ? err_clipped : 0.0f;
            g_v = sq > sq_clipped ? err : sq < sq_clipped ? g_clipped : 0.5f * (err + g_clipped);
            sum_vf += sq > sq_clipped ? sq : sq_clipped;
        } else {
            g_v = err;
            sum_vf += err * err;
        }
        g_value[i] = a->vf_coef * g_v * (2.0f * inv_b);
    }
    /* the entropy bonus's gradient on log_std: d(-ent_coef mean H)/d log_std_j = -ent_coef */
    if (gaussian)
        for (int j = 0; j < A; j++) a->grad_log_std[j] += -a->ent_coef;
    a->metrics[0] = (float)(sum_pg / B);
    a->metrics[1] = (float)(sum_vf / B);
    a->metrics[2] = (float)(sum_ent / B);
    a->metrics[3] = (float)(sum_kl / B);
    a->metrics[4] = (float)(sum_clipped / B);

    /* backward through the output layers */
    gemm(a->sgemm, 1, 0, A, HL, B, 1.0f, g_logits, A, top_actor, HL, 1.0f, a->grad_actor_w, HL);
    gemm(a->sgemm, 1, 0, 1, HL, B, 1.0f, g_value, 1, top_critic, HL, 1.0f, a->grad_critic_w, HL);
    double gb_c = 0.0;
    for (int i = 0; i < B; i++) {
        gb_c += g_value[i];
        for (int j = 0; j < A; j++) a->grad_actor_b[j] += g_logits[(size_t)i * A + j];
    }
    a->grad_critic_b[0] += (float)gb_c;
    gemm(a->sgemm, 0, 0, B, HL, A, 1.0f, g_logits, A, a->actor_w, HL, 0.0f, g_h, HL);
    for (int i = 0; i < B; i++)
        for (int j = 0; j < HL; j++) g_h[(size_t)(B + i) * HL + j] = g_value[i] * a->critic_w[j];

    /* and through the hidden layers: g_z = g_h act'(z), dW += g_z^T h_in, db += sum g_z, g_h = g_z W */
    for (int l = L - 1; l >= 0; l--) {
        const int H = a->widths[l], Hin = l ? a->widths[l - 1] : D;
        for (int k = 0; k < 2; k++) {
            const float *h = hidden[l] + (size_t)k * R * H;  /* the batch's rows come first */
            float *g = g_h + (size_t)k * B * H;
            for (size_t e = 0; e < (size_t)B * H; e++)
                g[e] *= a->activation == 0 ? 1.0f - h[e] * h[e] : (h[e] > 0.0f ? 1.0f : 0.0f);
        }
        for (int k = 0; k < 2; k++) {
            const float *g_z = g_h + (size_t)k * B * H;
            const float *in = l ? hidden[l - 1] + (size_t)k * R * Hin : a->obs;
            gemm(a->sgemm, 1, 0, H, Hin, B, 1.0f, g_z, H, in, Hin, 1.0f, a->grad_weights[l] + (size_t)k * H * Hin, Hin);
            float *gb = a->grad_biases[l] + (size_t)k * H;
            for (int i = 0; i < B; i++)
                for (int j = 0; j < H; j++) gb[j] += g_z[(size_t)i * H + j];
            if (l)
                gemm(a->sgemm, 0, 0, B, Hin, H, 1.0f, g_z, H, a->weights[l] + (size_t)k * H * Hin, Hin, 0.0f,
                     g_prev + (size_t)k * B * Hin, Hin);
        }
        float *t = g_h; g_h = g_prev; g_prev = t;
    }
    free(hidden);
    free(mem);
    return 0;
}

/* The collector's per-step call: the actor MLP's forward pass on a few observations and a
 * Categorical sample by the Gumbel-max trick, from uniforms torch drew (so torch's generator,
 * seeding and all, still decides every action), as ascent.distributions.sample_categorical. */
typedef struct {
    sgemm_fn sgemm;
    int32_t batch, num_linear, activation;
    const int32_t *sizes;             /* [num_linear + 1]: input width, hidden widths, actions */
    const float *const *weights;      /* [num_linear] each [sizes[l + 1]][sizes[l]] */
    const float *const *biases;       /* [num_linear] */
    const float *obs;                 /* [B][sizes[0]] */
    const float *uniforms;            /* [B][actions], in [0, 1) */
    int64_t *actions;                 /* out [B] */
    float *log_probs;                 /* out [B] */
    /* ascent_gaussian_sample: uniforms hold standard normal noise [B][actions], box_actions
     * receives mean + exp(log_std) noise */
    const float *log_std;             /* [actions] */
    float *box_actions;               /* out [B][actions] */
    int32_t masked;                   /* ascent_categorical_sample: obs's last columns are the action mask */
    /* ascent_categorical_sample: the logits are num_parts Categoricals' side by side (a
     * MultiDiscrete's, part_sizes[k] each), actions [B][num_parts], and the uniforms one [B][size]
     * block per part, as one torch.rand per part draws them (ascent.distributions
     * .sample_multi_categorical); the log-prob is the sum over parts. One part: a Categorical. */
    int32_t num_parts;
    const int32_t *part_sizes;
} sample_args;

/* The MLP's forward pass: returns its last layer's output [B][sizes[L]] inside mem, which holds
 * 2 B max(sizes[1..L]) floats (mlp_scratch), or NULL if mem is NULL. */
static size_t mlp_scratch(const sample_args *a) {
    int wmax = 0;
    for (int l = 1; l <= a->num_linear; l++) wmax = a->sizes[l] > wmax ? a->sizes[l] : wmax;
    return (size_t)2 * a->batch * wmax;
}

static const float *mlp_forward(const sample_args *a, float *mem) {
    if (!mem) return NULL;
    const int B = a->batch, L = a->num_linear;
    float *cur = mem, *next = mem + mlp_scratch(a) / 2;
    const float *in = a->obs;
    for (int l = 0; l < L; l++) {
        linear(a->sgemm, B, a->sizes[l], a->sizes[l + 1], in, a->weights[l], a->biases[l],
               l == L - 1 ? ACT_NONE : a->activation, cur);
        in = cur;
        float *t = cur; cur = next; next = t;
    }
    return in;
}

/* The MLP's output alone, into out [B][sizes[L]] (uniforms, actions and log_probs unused): the
 * critic's V(s) for the collector's value estimates. 0: done; 1: out of memory. */
int ascent_mlp_forward(const sample_args *a, float *out) {
    float *mem = malloc(sizeof(float) * mlp_scratch(a));
    const float *y = mlp_forward(a, mem);
    if (!y) return 1;
    memcpy(out, y, sizeof(float) * (size_t)a->batch * a->sizes[a->num_linear]);
    free(mem);
    return 0;
}

/* A critic fitted on its own (TRPO's): the gradient of mean((V(s) - target)^2) over the batch,
 * added into grad_weights / grad_biases (each layer's, as weights), V(s) the MLP's one output;
 * the loss into *loss. Every layer's output is kept for the backward pass. 0: done; 1: out of
 * memory. */
int ascent_value_step(const sample_args *a, const float *targets, float *const *grad_weights,
                      float *const *grad_biases, float *loss) {
    const int B = a->batch, L = a->num_linear;
    size_t total = 0;
    int wmax = a->sizes[0];
    for (int l = 1; l <= L; l++) {
        total += (size_t)B * a->sizes[l];
        wmax = a->sizes[l] > wmax ? a->sizes[l] : wmax;
    }
    float *mem = malloc(sizeof(float) * (total + (size_t)2 * B * wmax));
    if (!mem) return 1;
    float *outs[64];
    if (L > 64) { free(mem); return 1; }
    float *at = mem;
    const float *in = a->obs;
    for (int l = 0; l < L; l++) {
        outs[l] = at;
        linear(a->sgemm, B, a->sizes[l], a->sizes[l + 1], in, a->weights[l], a->biases[l],
               l == L - 1 ? ACT_NONE : a->activation, outs[l]);
        in = outs[l];
        at += (size_t)B * a->sizes[l + 1];
    }
    float *dz = at, *dx = at + (size_t)B * wmax;
    const float *v = outs[L - 1];
    double sum = 0.0;
    for (int i = 0; i < B; i++) {
        const float e = v[i] - targets[i];
        sum += (double)e * e;
        dz[i] = 2.0f * e / (float)B;
    }
    *loss = (float)(sum / B);
    for (int l = L - 1; l >= 0; l--) {
        const int n_in = a->sizes[l], n_out = a->sizes[l + 1];
        const float *x = l == 0 ? a->obs : outs[l - 1];
        /* dW += dz^T x, db += the column sums of dz */
        gemm(a->sgemm, 1, 0, n_out, n_in, B, 1.0f, dz, n_out, x, n_in, 1.0f, grad_weights[l], n_in);
        float *gb = grad_biases[l];
        for (int i = 0; i < B; i++)
            for (int j = 0; j < n_out; j++) gb[j] += dz[(size_t)i * n_out + j];
        if (l == 0) break;
        /* back through the layer below's activation: dx = dz W, then times act'(its output) */
        gemm(a->sgemm, 0, 0, B, n_in, n_out, 1.0f, dz, n_out, a->weights[l], n_in, 0.0f, dx, n_in);
        const float *h = outs[l - 1];
        for (size_t k = 0; k < (size_t)B * n_in; k++)
            dx[k] *= a->activation == ACT_TANH ? 1.0f - h[k] * h[k] : (h[k] > 0.0f ? 1.0f : 0.0f);
        float *t = dz; dz = dx; dx = t;
    }
    free(mem);
    return 0;
}

int ascent_categorical_sample(const sample_args *a) {
    const int B = a->batch, A = a->sizes[a->num_linear];
    float *mem = malloc(sizeof(float) * mlp_scratch(a));
    float *in = (float *)mlp_forward(a, mem);
    if (!in) return 1;
    if (a->masked) mask_logits(B, a->sizes[0], A, a->obs, in);
    const float tiny = 1.17549435e-38f; /* torch.finfo(float32).tiny, the uniforms' floor */
    const int K = a->num_parts;
    for (int i = 0; i < B; i++) {
        float log_prob = 0.0f;
        for (int k = 0, off = 0; k < K; off += a->part_sizes[k], k++) {
            const int n = a->part_sizes[k];
            const float *l_i = in + (size_t)i * A + off, *u_i = a->uniforms + (size_t)B * off + (size_t)i * n;
            const float lse = log_sum_exp(l_i, n);
            int best = 0;
            float best_score = 0.0f;
            for (int j = 0; j < n; j++) {
                const float u = u_i[j] < tiny ? tiny : u_i[j];
                const float score = (l_i[j] - lse) - logf(-logf(u));
                if (j == 0 || score > best_score) { best = j; best_score = score; }
            }
            a->actions[(size_t)i * K + k] = best;
            log_prob += l_i[best] - lse;
        }
        a->log_probs[i] = log_prob;
    }
    free(mem);
    return 0;
}

/* One Bernoulli per bit from the actor MLP's logits and uniforms torch drew, as
 * ascent.distributions.sample_bernoulli: bit = [u < sigmoid(l)], log p summed over bits, the bits
 * into box_actions [B][A] as 0.0 / 1.0. */
int ascent_bernoulli_sample(const sample_args *a) {
    const int B = a->batch, A = a->sizes[a->num_linear];
    float *mem = malloc(sizeof(float) * mlp_scratch(a));
    const float *logits = mlp_forward(a, mem);
    if (!logits) return 1;
    for (int i = 0; i < B; i++) {
        const float *l_i = logits + (size_t)i * A, *u_i = a->uniforms + (size_t)i * A;
        float *x_i = a->box_actions + (size_t)i * A;
        float log_prob = 0.0f;
        for (int j = 0; j < A; j++) {
            const float l = l_i[j];
            x_i[j] = u_i[j] < 1.0f / (1.0f + expf(-l)) ? 1.0f : 0.0f;
            log_prob += -((l < 0.0f ? -l : 0.0f) + log1pf(expf(-fabsf(l)))) - (1.0f - x_i[j]) * l;
        }
        a->log_probs[i] = log_prob;
    }
    free(mem);
    return 0;
}

/* A diagonal-Gaussian sample from the actor MLP's mean and noise torch drew, as
 * ascent.distributions.sample_gaussian: a = mean + exp(log_std) noise,
 * log p = sum_j (-noise_j^2 / 2 - log_std_j - log(2 pi) / 2). */
int ascent_gaussian_sample(const sample_args *a) {
    const int B = a->batch, A = a->sizes[a->num_linear];
    float *mem = malloc(sizeof(float) * mlp_scratch(a));
    const float *mean = mlp_forward(a, mem);
    if (!mean) return 1;
    const float half_log_2pi = 0.5f * (float)log(2.0 * M_PI);
    for (int i = 0; i < B; i++) {
        const float *m_i = mean + (size_t)i * A, *n_i = a->uniforms + (size_t)i * A;
        float *x_i = a->box_actions + (size_t)i * A;
        float log_prob = 0.0f;
        for (int j = 0; j < A; j++) {
            x_i[j] = m_i[j] + expf(a->log_std[j]) * n_i[j];
            log_prob += -0.5f * (n_i[j] * n_i[j]) - a->log_std[j] - half_log_2pi;
        }
        a->log_probs[i] = log_prob;
    }
    free(mem);
    return 0;
}

/* Generalized advantage estimation over a [T][N] rollout, as ascent.returns.gae computes it: in
 * double, the same operations in the same order (so the float32 result is the same to the bit),
 * the backward recursion in one pass instead of T NumPy ops.
 *   delta_t = r_t + (gamma (1 - terminated_t)) V(s_{t+1}) - V(s_t)
 *   A_t     = delta_t + ((gamma lam) (1 - done_t)) A_{t+1}                                  */
static void gae_from_values(int T, int N, const float *rewards, const float *values, const float *next_values,
                            const uint8_t *terminated, const uint8_t *dones, double gamma, double lam, float *out) {
    const double gl = gamma * lam;
    for (int i = 0; i < N; i++) {
        double running = 0.0;
        for (int t = T - 1; t >= 0; t--) {
            const size_t k = (size_t)t * N + i;
            const double delta = ((double)rewards[k] + (gamma * (1.0 - terminated[k])) * (double)next_values[k])
                                 - (double)values[k];
            running = delta + (gl * (1.0 - dones[k])) * running;
            out[k] = (float)running;
        }
    }
}

void ascent_gae(int T, int N, const float *rewards, const float *values, const float *next_values,
                const uint8_t *terminated, const uint8_t *dones, double gamma, double lam, float *out) {
    gae_from_values(T, N, rewards, values, next_values, terminated, dones, gamma, lam, out);
}

/* One step of n CartPole-v1 envs, in place: Gymnasium's Euler step operation for operation in
 * double (libm's sin and cos, as Gymnasium's math.sin and math.cos; built with
 * -ffp-contract=off, so no multiply-add is fused and every rounding is Python's), its
 * termination test, and the time limit. Writes the float32 observation that followed each
 * action; returns how many envs are done (the caller resets those). */
int ascent_cartpole_step(int n, double *state, const int64_t *actions, int64_t *steps, int64_t max_steps,
                         float *next_obs, uint8_t *terminated, uint8_t *truncated) {
    const double gravity = 9.8, masspole = 0.1, total_mass = 0.1 + 1.0, length = 0.5;
    const double polemass_length = 0.1 * 0.5, force_mag = 10.0, tau = 0.02;
    const double theta_threshold = 12 * 2 * M_PI / 360, x_threshold = 2.4;
    int done = 0;
    for (int i = 0; i < n; i++) {
        double *s = state + (size_t)4 * i;
        const double x = s[0], x_dot = s[1], theta = s[2], theta_dot = s[3];
        const double force = actions[i] == 1 ? force_mag : -force_mag;
        const double costheta = cos(theta), sintheta = sin(theta);
        const double temp = (force + polemass_length * (theta_dot * theta_dot) * sintheta) / total_mass;
        const double thetaacc = (gravity * sintheta - costheta * temp)
                                / (length * (4.0 / 3.0 - masspole * (costheta * costheta) / total_mass));
        const double xacc = temp - polemass_length * thetaacc * costheta / total_mass;
        s[0] = x + tau * x_dot;
        s[1] = x_dot + tau * xacc;
        s[2] = theta + tau * theta_dot;
        s[3] = theta_dot + tau * thetaacc;
        for (int j = 0; j < 4; j++) next_obs[(size_t)4 * i + j] = (float)s[j];
        terminated[i] = s[0] < -x_threshold || s[0] > x_threshold || s[2] < -theta_threshold || s[2] > theta_threshold;
        steps[i] += 1;
        truncated[i] = steps[i] >= max_steps;
        done += terminated[i] || truncated[i];
    }
    return done;
}

/* The flat optimisers' update (ascent/optim.py) over n floats in one pass each.
 * Clipping: the L2 norm in double, then torch's coefficient min(max_norm / (norm + 1e-6), 1). */
float ascent_clip_grad_norm(int64_t n, float *grad, float max_norm) {
    double sq = 0.0;
    for (int64_t i = 0; i < n; i++) sq += (double)grad[i] * grad[i];
    const float norm = (float)sqrt(sq);
    if (max_norm > 0.0f) {
        float coef = max_norm / (norm + 1e-6f);
        if (coef < 1.0f)
            for (int64_t i = 0; i < n; i++) grad[i] *= coef;
    }
    return norm;
}

/* Adam with torch's bias correction (step already advanced), as torch._fused_adam_:
 * m = lerp(m, g, 1 - beta1), v = beta2 v + (1 - beta2) g^2,
 * p -= lr / (1 - beta1^t) * m / (sqrt(v) / sqrt(1 - beta2^t) + eps). */
void ascent_adam(int64_t n, float *param, const float *grad, float *exp_avg, float *exp_avg_sq, double step,
                 double lr, double beta1, double beta2, double eps) {
    const float step_size = (float)(lr / (1.0 - pow(beta1, step)));
    const float bias2_sqrt = (float)sqrt(1.0 - pow(beta2, step));
    const float b1 = (float)(1.0 - beta1), b2 = (float)beta2, one_minus_b2 = (float)(1.0 - beta2), e = (float)eps;
    for (int64_t i = 0; i < n; i++) {
        const float g = grad[i];
        const float m = exp_avg[i] + b1 * (g - exp_avg[i]);
        const float v = b2 * exp_avg_sq[i] + one_minus_b2 * g * g;
        exp_avg[i] = m;
        exp_avg_sq[i] = v;
        param[i] -= step_size * m / (sqrtf(v) / bias2_sqrt + e);
    }
}

/* RMSprop without momentum or centring, the ops of torch.optim.RMSprop in its order and rounding:
 * v = v * alpha + ((1 - alpha) * g) * g; p = p + (-lr * g) / (sqrt(v) + eps). */
void ascent_rmsprop(int64_t n, float *param, const float *grad, float *square_avg, float lr, float alpha,
                    float one_minus_alpha, float eps) {
    for (int64_t i = 0; i < n; i++) {
        const float g = grad[i];
        const float v = square_avg[i] * alpha + one_minus_alpha * g * g;
        square_avg[i] = v;
        param[i] = param[i] + (-lr * g) / (sqrtf(v) + eps);
    }
}

/* The collector's per-step observation normalising and reward scaling, in place, where NumPy's
 * per-call cost on rows of ~10 floats is most of a MuJoCo step: operation for operation the NumPy
 * code of RunningNorm and RewardScaler (ascent/networks.py, ascent/envs/wrappers.py), so the
 * results are equal to the bit. */

/* (mean, var) of the data so far, c rows of it, merged with a batch of n rows of mean batch_mean
 * and population variance batch_var, in double, as _merged_moments does it */
static inline void merge_moments(double *mean, double *var, double c, double n, double batch_mean, double batch_var) {
    const double total = c + n, delta = batch_mean - *mean;
    const double new_mean = *mean + delta * n / total;
    *var = (*var * c + batch_var * n + delta * delta * c * n / total) / total;
    *mean = new_mean;
}

/* clipped as maximum then minimum, so a NaN passes through as NumPy's does */
static inline float clip_float(float x, float clip) {
    x = x < -clip ? -clip : x;
    return x > clip ? clip : x;
}

/* n rows of both observations normalised in float with the (new) moments */
static void normalise_rows(int n, int d, const double *mean, const double *var, float clip, const float *raw_obs,
                           const float *raw_next, float *out_obs, float *out_next) {
    for (int j = 0; j < d; j++) {
        const float m = (float)mean[j], s = sqrtf((float)var[j] + 1e-8f);
        for (int i = 0; i < n; i++) {
            const size_t k = (size_t)i * d + j;
            out_obs[k] = clip_float((raw_obs[k] - m) / s, clip);
            out_next[k] = clip_float((raw_next[k] - m) / s, clip);
        }
    }
}

/* the rewards divided by the float std of the returns, clipped; each return reset where its
 * episode ended */
static void scale_rewards(int n, double var, float clip, const float *reward, const uint8_t *terminated,
                          const uint8_t *truncated, double *ret, float *out) {
    const float std = (float)sqrt(var + 1e-8);
    for (int i = 0; i < n; i++) {
        if (terminated[i] || truncated[i]) ret[i] = 0.0;
        out[i] = clip_float(reward[i] / std, clip);
    }
}

/* One env: RunningNorm's update with the row the env continues from (NumPy's one-row path: that
 * row is the batch mean, its variance exactly zero), then both rows normalised. The last
 * `passthrough` columns (an action mask's) keep their moments, mean 0 and variance 1, as
 * RunningNorm resets them after each update, so normalising leaves them as they are. */
void ascent_obs_norm_step(int d, int passthrough, const float *raw_obs, const float *raw_next, double *mean,
                          double *var, double *count, float clip, float *out_obs, float *out_next) {
    const double c = *count;
    for (int j = 0; j < d - passthrough; j++) merge_moments(mean + j, var + j, c, 1.0, (double)raw_obs[j], 0.0);
    *count = c + 1.0;
    normalise_rows(1, d, mean, var, clip, raw_obs, raw_next, out_obs, out_next);
}

/* n > 1 envs: the batch mean and (population) variance in double, each a sum over the rows in
 * row order divided by n, as NumPy reduces axis 0 of a C-contiguous array. */
void ascent_obs_norm_rows(int n, int d, int passthrough, const float *raw_obs, const float *raw_next, double *mean,
                          double *var, double *count, float clip, float *out_obs, float *out_next) {
    const double c = *count;
    for (int j = 0; j < d - passthrough; j++) {
        double sum = 0.0;
        for (int i = 0; i < n; i++) sum += (double)raw_obs[(size_t)i * d + j];
        const double batch_mean = sum / (double)n;
        double sq = 0.0;
        for (int i = 0; i < n; i++) {
            const double dev = (double)raw_obs[(size_t)i * d + j] - batch_mean;
            sq += dev * dev;
        }
        merge_moments(mean + j, var + j, c, (double)n, batch_mean, sq / (double)n);
    }
    *count = c + (double)n;
    normalise_rows(n, d, mean, var, clip, raw_obs, raw_next, out_obs, out_next);
}

/* 2 to 7 envs' reward scaling: the discounted returns in double, their batch mean and variance
 * summed in index order (NumPy's summation of fewer than 8 values) and merged, then the rewards
 * scaled. */
void ascent_reward_scale_rows(int n, double *ret, double *mean, double *var, double *count, double gamma,
                              float clip, const float *reward, const uint8_t *terminated, const uint8_t *truncated,
                              float *out) {
    double sum = 0.0;
    for (int i = 0; i < n; i++) {
        ret[i] = ret[i] * gamma;
        ret[i] = ret[i] + (double)reward[i];
        sum += ret[i];
    }
    const double batch_mean = sum / (double)n;
    double sq = 0.0;
    for (int i = 0; i < n; i++) {
        const double dev = ret[i] - batch_mean;
        sq += dev * dev;
    }
    const double c = *count;
    merge_moments(mean, var, c, (double)n, batch_mean, sq / (double)n);
    *count = c + (double)n;
    scale_rewards(n, var[0], clip, reward, terminated, truncated, ret, out);
}

/* One env's reward scaling: its return is the batch mean, the batch variance exactly zero. */
void ascent_reward_scale_step(double *ret, double *mean, double *var, double *count, double gamma, float clip,
                              const float *reward, const uint8_t *terminated, const uint8_t *truncated,
                              float *out) {
    ret[0] = ret[0] * gamma + (double)reward[0];
    const double c = *count;
    merge_moments(mean, var, c, 1.0, ret[0], 0.0);
    *count = c + 1.0;
    scale_rewards(1, var[0], clip, reward, terminated, truncated, ret, out);
}
