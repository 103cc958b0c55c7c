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
// Syntax: `array[N] T` (stanc >= 2.26), nothing newer than stanc 2.27.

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
  // Prior settings (as in hierarchical_suffstat.stan).
  vector[9] M_a_prior_mean;
  real<lower=0> M_a_prior_sd;
  real<lower=0> tau_a_prior_sd;
  real<lower=0> sigma_prior_sd;
  real<lower=0> lkj_eta_a;
  real<lower=0> lkj_eta;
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

  // Likelihood impact by impact, with normalising constants.
  for (k in 1:N) {
    target += multi_normal_cholesky_lpdf(y[k] | A[point[k]] * x[k], L_Sigma);
  }
}

generated quantities {
  matrix[9, 9] Sigma_a = multiply_lower_tri_self_transpose(diag_pre_multiply(tau_a, L_a));
  matrix[9, 9] Omega_a = multiply_lower_tri_self_transpose(L_a);
  matrix[3, 3] Sigma = multiply_lower_tri_self_transpose(diag_pre_multiply(sigma, L_e));
  matrix[3, 3] Omega = multiply_lower_tri_self_transpose(L_e);
  // Pointwise log-likelihood per impact (for LOO).
  vector[N] log_lik;
  {
    matrix[3, 3] L_Sigma = diag_pre_multiply(sigma, L_e);
    for (k in 1:N) {
      log_lik[k] = multi_normal_cholesky_lpdf(y[k] | vec_to_A(a[point[k]]) * x[k], L_Sigma);
    }
  }
}
