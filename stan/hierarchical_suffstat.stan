// Stochastic bouncing model (Bourrier et al., sections 3.2-3.4), centred
// parametrisation, likelihood from per-point sufficient statistics.
//
// Generalised velocity V = (v_x, v_y, R_b * omega). For impact point p and
// incident condition k:
//     vec(A_p)  ~ N(M_a, Sigma_a)                 (9 coefficients, row-major:
//                                                   a_xx a_xy a_xw a_yx a_yy a_yw
//                                                   a_wx a_wy a_ww)
//     V_re_pk   ~ N(A_p V_in_pk, Sigma)
//
// With x = V_in, y = V_re and, for point p,
//     S_xx = sum_k x x',  S_yx = sum_k y x',  S_yy = sum_k y y',  n_p impacts,
// the Gaussian log-likelihood of point p is exactly
//     -3 n_p / 2 log(2 pi) - n_p / 2 log|Sigma|
//     - 1/2 tr(Sigma^-1 (S_yy - A S_yx' - S_yx A' + A S_xx A'))
// because sum_k (y - A x)(y - A x)' = S_yy - S_yx A' - A S_xy + A S_xx A'
// with S_xy = S_yx'. The cost per gradient is O(P), independent of the
// number of impacts.
//
// Syntax: `array[N] T` declarations (stanc >= 2.26); nothing newer than
// stanc 2.27 is used, so the program also compiles with pystan 3.10's stanc.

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

  // Log-likelihood of the n impacts of one point from their sufficient
  // statistics, given Sigma^-1 and log|Sigma| (shared by all points).
  real suffstat_loglik(matrix A, matrix S_xx, matrix S_yx, matrix S_yy,
                       int n, matrix Sigma_inv, real log_det_Sigma) {
    // Residual scatter matrix sum_k (y - A x)(y - A x)'.
    matrix[3, 3] Q = S_yy - A * S_yx' - S_yx * A' + A * S_xx * A';
    // tr(Sigma^-1 Q) = sum of the elementwise product (both symmetric).
    return -0.5 * n * (3 * log(2 * pi()) + log_det_Sigma)
           - 0.5 * sum(Sigma_inv .* Q);
  }
}

data {
  int<lower=1> P;                  // number of impact points
  array[P] int<lower=1> n;         // number of impacts of each point
  array[P] matrix[3, 3] S_xx;      // sum_k V_in V_in'
  array[P] matrix[3, 3] S_yx;      // sum_k V_re V_in'
  array[P] matrix[3, 3] S_yy;      // sum_k V_re V_re'
  // Prior settings (see docs/bouncing.md).
  vector[9] M_a_prior_mean;        // prior mean of M_a
  real<lower=0> M_a_prior_sd;      // prior sd of every entry of M_a
  real<lower=0> tau_a_prior_sd;    // half-normal scale of the sd's of vec(A)
  real<lower=0> sigma_prior_sd;    // half-normal scale of the residual sd's
  real<lower=0> lkj_eta_a;         // LKJ shape of the correlation of vec(A)
  real<lower=0> lkj_eta;           // LKJ shape of the residual correlation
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
  // Sigma_a = diag(tau_a) L_a L_a' diag(tau_a); Sigma likewise.
  matrix[9, 9] L_Sigma_a = diag_pre_multiply(tau_a, L_a);
  matrix[3, 3] L_Sigma = diag_pre_multiply(sigma, L_e);
  matrix[3, 3] Sigma_inv = chol2inv(L_Sigma);
  real log_det_Sigma = 2 * sum(log(diagonal(L_Sigma)));

  // Priors.
  M_a ~ normal(M_a_prior_mean, M_a_prior_sd);
  tau_a ~ normal(0, tau_a_prior_sd);      // half-normal (lower bound 0)
  L_a ~ lkj_corr_cholesky(lkj_eta_a);
  sigma ~ normal(0, sigma_prior_sd);      // half-normal
  L_e ~ lkj_corr_cholesky(lkj_eta);

  // Population distribution of the per-point operators (centred).
  a ~ multi_normal_cholesky(M_a, L_Sigma_a);

  // Likelihood, one term per point (normalising constants included so that
  // target equals that of hierarchical_impacts.stan at the same values).
  for (p in 1:P) {
    target += suffstat_loglik(vec_to_A(a[p]), S_xx[p], S_yx[p], S_yy[p],
                              n[p], Sigma_inv, log_det_Sigma);
  }
}

generated quantities {
  // Covariance and correlation matrices of vec(A) and of the residual.
  matrix[9, 9] Sigma_a = multiply_lower_tri_self_transpose(diag_pre_multiply(tau_a, L_a));
  matrix[9, 9] Omega_a = multiply_lower_tri_self_transpose(L_a);
  matrix[3, 3] Sigma = multiply_lower_tri_self_transpose(diag_pre_multiply(sigma, L_e));
  matrix[3, 3] Omega = multiply_lower_tri_self_transpose(L_e);
  // Per-point log-likelihood (for leave-one-point-out LOO).
  vector[P] log_lik_point;
  {
    matrix[3, 3] L_Sigma = diag_pre_multiply(sigma, L_e);
    matrix[3, 3] Sigma_inv = chol2inv(L_Sigma);
    real log_det_Sigma = 2 * sum(log(diagonal(L_Sigma)));
    for (p in 1:P) {
      log_lik_point[p] = suffstat_loglik(vec_to_A(a[p]), S_xx[p], S_yx[p], S_yy[p],
                                         n[p], Sigma_inv, log_det_Sigma);
    }
  }
}
