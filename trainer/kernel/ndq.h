/* Compiled double-DQN gradient step of trainer/dqn.py (``DQNAgent``): the MLP forward passes with or
 * without quantization-aware training, the double-DQN / advantage-learning targets, the squared TD
 * loss and the large-margin teacher loss, their backward pass, Adam (torch.optim.Adam's algorithm),
 * the soft target update; and the greedy forward pass the agent acts with.
 *
 * Every candidate (one independent learner) has its parameters as one float32 row laid out as torch's
 * ``QNetwork.parameters()``: W0 (width[1], width[0]) row-major, b0 (width[1]), W1, b1, ... The caller
 * owns every array (C rows of everything per-candidate) and the scratch ``work``: no call allocates.
 * Arithmetic is float32 in numpy's order of operations (a multiply and an add fused where the compiler
 * contracts them, on a CPU with FMA: ndq.c), rounding half to even (``nearbyintf`` / ``nearbyint`` in
 * the default rounding mode, numpy's ``rint``); a matrix product's sums run in input order and nothing
 * depends on threads or timing (ndq_train's threads each take whole candidates), so results are the
 * same bit for bit on every run of one machine, with any thread count.
 */
#ifndef NDQ_H
#define NDQ_H

#include <stddef.h>
#include <stdint.h>

#define NDQ_MAX_LAYERS 8   /* Linear layers of the MLP (hidden layers + 1) */
#define NDQ_MAX_THREADS 64 /* ndq_train's threads */

#define NDQ_OK 0
#define NDQ_E_SHAPE 1      /* a layer count or width out of range */
#define NDQ_E_ACTION 2     /* an action or teacher's action outside 0..n_act-1 (teacher: -1 allowed) */

typedef struct {
    int n_layers;                     /* Linear layers, 1..NDQ_MAX_LAYERS */
    int width[NDQ_MAX_LAYERS + 1];    /* width[0] = n_obs, width[n_layers] = n_act */
    int qat;                          /* quantization-aware training (trainer/networks.py) */
    float in_scale;                   /* the input grid's step: the first bias's input scale (0: none) */
} ndq_net;

typedef struct {
    int double_dqn;                   /* 1: online argmax, target value; 0: target max */
    float gamma, action_gap_alpha, teacher_weight, teacher_margin, tau;
    double learning_rate;
} ndq_hyper;

/* Floats per candidate of the parameter row, of a rounded network (``ndq_round``), and of the scratch
 * a call with ``rows`` rows needs (``ndq_forward``: rows = B; ``ndq_train``: rows = 2 b). */
size_t ndq_n_params(const ndq_net *net);
size_t ndq_rounded_size(const ndq_net *net);
size_t ndq_work_size(const ndq_net *net, int rows);

/* The network as every forward pass that does not observe ranges uses it, per candidate: with QAT the
 * fake-quantized weights, the biases at their int32 rounding and each hidden output's scale from the
 * ranges ``amax`` (C, n_layers - 1); without QAT the parameters themselves. Returns NDQ_OK or
 * NDQ_E_SHAPE. */
int ndq_round(const ndq_net *net, int n_cand, const float *params, const float *amax, float *rounded);

/* Q values q (C, rows, n_act) of normalized inputs x (C, rows, n_obs) through ``rounded``. */
int ndq_forward(const ndq_net *net, int n_cand, const float *rounded, const float *x, int rows, float *q,
                float *work);

/* Candidate c's first n_steps[c] gradient steps at minibatch size b = batch, step k on x[k, c] = [obs; next_obs] (K, C, 2b, n_obs)
 * and actions, rewards, dones, steps, teacher (K, C, b) (teacher -1: no label). Updates in place
 * params, params_t, adam_m, adam_v (C, P), grad (C, P, the last step's gradient), amax, amax_t
 * (C, n_layers - 1), updates (C); writes loss (C) and last_target (C, b) of each candidate's last
 * step (untouched for a candidate without steps). k_max = K >= every n_steps[c]. The candidates run
 * on min(n_threads, C) threads (1..NDQ_MAX_THREADS; the calling thread one of them), candidate c on
 * thread c mod that; ``work`` holds one scratch of ndq_work_size(net, 2 b) floats per thread. Returns
 * NDQ_OK, NDQ_E_SHAPE or NDQ_E_ACTION (checked before anything is written). */
int ndq_train(const ndq_net *net, const ndq_hyper *hyper, int n_cand, int k_max, int batch, const int64_t *n_steps,
              float *params, float *params_t, float *adam_m, float *adam_v, float *grad, float *amax,
              float *amax_t, int64_t *updates, const float *x, const int64_t *actions, const float *rewards,
              const float *dones, const float *steps, const int64_t *teacher, double *loss, float *last_target,
              float *work, int n_threads);

#endif
