// Stochastic bouncing model, centred parametrisation, per-impact likelihood.
//
// Same model, parameters (names and order) and priors as
// hierarchical_suffstat.stan, but the likelihood is written impact by impact:
//     V_re_k ~ N(A_{point[k]} V_in_k, Sigma).
// Uses: (1) the agreement test (at identical unconstrained parameters its
// log density equals that of hierarchical_suffstat.stan); (2) pointwise
// log-likelihoods per impact for LOO. It costs O(number of impacts) per
// gradient, so prefer the sufficient-statistics program for fitting.
//
// Speed: the likelihood is evaluated impact by impact, but per point in
// matrix form: with the impacts of point p as rows of X_p, Y_p (n_p x 3),
//     sum_k log N(y_k | A_p x_k, Sigma)
//       = -n_p/2 (3 log(2 pi) + log|Sigma|) - 1/2 |L_Sigma^-1 (Y_p - X_p A_p')'|_F^2,
// one data-by-parameter matrix product and one triangular solve per point,
// each a single node of Stan's autodiff. Measured on 100 points x 150
// impacts: a loop of N scalar multi_normal_cholesky_lpdf calls, and then
// one vectorised call over an array of N mean vectors, both left NUTS short
// of iteration 100 after 15-17 min (see docs/bouncing.md). The per-impact
// log_lik of generated quantities is only written with compute_log_lik = 1
// (LOO, the agreement checks): N values per draw cost PyStan more to decode
// than the sampling itself.
//
// Syntax: `array[N] T` (stanc >= 2.26), nothing newer than stanc 2.27
// (ternary array sizes are older).

functions {
  // 3x3 operator A from its row-major vectorisation (a_xx a_xy a_xw a_yx ...).
  matrix vec_to_A(vector a) {
    matrix[3, 3] A;
    for (r in 1:3) {
      for (c in 1:3) {
        A[r, c] = a[3 * (r - 1) + c];
      }
    }
    return A;
  }
}

data {
  int<lower=1> P;                          // number of impact points
  int<lower=1> N;                          // number of impacts
  array[N] int<lower=1, upper=P> point;    // impact point of each impact
  array[N] vector[3] x;                    // V_in = (v_x, v_y, R_b omega)
  array[N] vector[3] y;                    // V_re
  int<lower=0, upper=1> compute_log_lik;   // 1: per-impact log_lik in generated quantities
  // Prior settings (as in hierarchical_suffstat.stan).
  vector[9] M_a_prior_mean;
  real<lower=0> M_a_prior_sd;
  real<lower=0> tau_a_prior_sd;
  real<lower=0> sigma_prior_sd;
  real<lower=0> lkj_eta_a;
  real<lower=0> lkj_eta;
}

transformed data {
  // The impacts sorted by point, as matrices (rows x', y'), and the block
  // of rows of each point: start[p] .. start[p] + n_p[p] - 1.
  array[N] int order = sort_indices_asc(point);
  matrix[N, 3] X_s;
  matrix[N, 3] Y_s;
  array[P] int n_p = rep_array(0, P);
  array[P] int start;
  for (k in 1:N) {
    X_s[k] = x[order[k]]';
    Y_s[k] = y[order[k]]';
    n_p[point[k]] += 1;
  }
  start[1] = 1;
  for (p in 2:P) {
    start[p] = start[p - 1] + n_p[p - 1];
  }
}

parameters {
  vector[9] M_a;                          // mean of vec(A_p)
  vector<lower=0>[9] tau_a;               // sd's of vec(A_p)
  cholesky_factor_corr[9] L_a;            // Cholesky factor of corr(vec(A_p))
  array[P] vector[9] a;                   // vec(A_p), one per point (centred)
  vector<lower=0>[3] sigma;               // residual sd's of V_re components
  cholesky_factor_corr[3] L_e;            // Cholesky factor of residual corr
}

model {
  matrix[9, 9] L_Sigma_a = diag_pre_multiply(tau_a, L_a);
  matrix[3, 3] L_Sigma = diag_pre_multiply(sigma, L_e);
  array[P] matrix[3, 3] A;
  for (p in 1:P) {
    A[p] = vec_to_A(a[p]);
  }

  // Priors (identical to hierarchical_suffstat.stan).
  M_a ~ normal(M_a_prior_mean, M_a_prior_sd);
  tau_a ~ normal(0, tau_a_prior_sd);
  L_a ~ lkj_corr_cholesky(lkj_eta_a);
  sigma ~ normal(0, sigma_prior_sd);
  L_e ~ lkj_corr_cholesky(lkj_eta);

  // Population distribution of the per-point operators.
  a ~ multi_normal_cholesky(M_a, L_Sigma_a);

  // Likelihood impact by impact (normalising constants included), point by
  // point in matrix form (see the header).
  {
    real q = 0;                 // sum_k (y_k - A x_k)' Sigma^-1 (y_k - A x_k)
    for (p in 1:P) {
      if (n_p[p] > 0) {
        matrix[n_p[p], 3] R = block(Y_s, start[p], 1, n_p[p], 3)
                              - block(X_s, start[p], 1, n_p[p], 3) * A[p]';
        q += dot_self(to_vector(mdivide_left_tri_low(L_Sigma, R')));
      }
    }
    target += -0.5 * N * (3 * log(2 * pi()) + 2 * sum(log(diagonal(L_Sigma)))) - 0.5 * q;
  }
}

generated quantities {
  matrix[9, 9] Sigma_a = multiply_lower_tri_self_transpose(diag_pre_multiply(tau_a, L_a));
  matrix[9, 9] Omega_a = multiply_lower_tri_self_transpose(L_a);
  matrix[3, 3] Sigma = multiply_lower_tri_self_transpose(diag_pre_multiply(sigma, L_e));
  matrix[3, 3] Omega = multiply_lower_tri_self_transpose(L_e);
  // Pointwise log-likelihood per impact (for LOO); empty unless asked for.
  vector[compute_log_lik ? N : 0] log_lik;
  if (compute_log_lik) {
    matrix[3, 3] L_Sigma = diag_pre_multiply(sigma, L_e);
    for (k in 1:N) {
      log_lik[k] = multi_normal_cholesky_lpdf(y[k] | vec_to_A(a[point[k]]) * x[k], L_Sigma);
    }
  }
}
