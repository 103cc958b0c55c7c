// Stochastic bouncing model (Bourrier et al., sections 3.2-3.4) with the
// per-point operators A_p integrated out analytically ("marginal" model).
// Same model and priors as hierarchical_suffstat.stan; NUTS only sees
// M_a, tau_a, L_a, sigma, L_e (9 + 9 + 36 + 3 + 3 = 60 unconstrained
// coordinates, whatever the number of points). The A_p are drawn exactly
// from their conditional posterior, in generated quantities (generate_A = 1)
// or by rockpipe.bouncing.marginal after sampling (same formulas).
//
// Model (row-major vec, a = vec(A) = (a_xx a_xy a_xw a_yx ... a_ww)):
//     a_p       ~ N(M_a, Sigma_a)
//     y_pk      ~ N(A_p x_pk, Sigma),     k = 1..n_p
// with A x = (I_3 kron x') a, so, writing X_k = I_3 kron x_k' (3 x 9),
//     sum_k log N(y_k | X_k a, Sigma)
//       = c_p + h_p' a - 1/2 a' P_p a,
//     P_p = sum_k X_k' Sigma^-1 X_k = Sigma^-1 kron S_xx          (9 x 9)
//     h_p = sum_k X_k' Sigma^-1 y_k = vec(Sigma^-1 S_yx)          (row-major)
//     c_p = -3 n_p/2 log(2 pi) - n_p/2 log|Sigma| - 1/2 tr(Sigma^-1 S_yy)
// (mixed product: (I kron x)(Sigma^-1 kron 1)(I kron x') = Sigma^-1 kron x x';
// block (r, s) of P_p is Sigma^-1[r, s] S_xx; (Sigma^-1 y) kron x =
// vec_rowmajor(Sigma^-1 y x')).
//
// Marginal likelihood of point p ("whitened form"). Whiten a = M_a + L u with L = chol(Sigma_a)
// = diag(tau_a) L_a and u ~ N(0, I_9):
//     c_p + h' a - 1/2 a' P a = ell_p(M_A) + g' u - 1/2 u' (L' P L) u,
//     ell_p(M_A) = suffstat log-lik of point p at A = M_A (= c + h'M - M'PM/2)
//     g          = L' (h - P M_a) = L' vec(Sigma^-1 (S_yx - M_A S_xx))
// so, with B = I_9 + L' P L = L_B L_B' (eigenvalues >= 1, well conditioned,
// no Sigma_a^-1 needed, stable as tau_a -> 0),
//     log p(y_p | M_a, Sigma_a, Sigma)
//       = ell_p(M_A) + 1/2 |L_B^-1 g|^2 - sum(log diag(L_B)).
// This equals the textbook form
//     c_p + 1/2 b'K^-1 b - 1/2 M'Sigma_a^-1 M - 1/2 log|Sigma_a| - 1/2 log|K|,
//     K = P + Sigma_a^-1, b = h + Sigma_a^-1 M
// (|Sigma_a||K| = |B|; L B^-1 L' = K^-1 by Woodbury), which the tests
// implement in numpy and check against the dense Gaussian of the stacked
// observations, y_p ~ N(X M_a, X Sigma_a X' + I kron Sigma).
//
// Faster equivalent form (used in the model block for every point whose
// S_xx is well conditioned, n_p >= 3): with G = S_xx^-1, the least-squares
// operator A_hat = S_yx G (a_hat its row-major vec) and residual scatter
// E = S_yy - S_yx G S_yx',
//     sum_k (y - A x)' Sigma^-1 (y - A x)
//       = tr(Sigma^-1 E) + (a - a_hat)' (Sigma^-1 kron S_xx) (a - a_hat),
// and integrating a ~ N(M_a, Sigma_a) out gives
//     log p(y_p | .) = -(3 n_p - 9)/2 log(2 pi) - 3/2 log|S_xx|
//                      - (n_p - 3)/2 log|Sigma| - 1/2 tr(Sigma^-1 E)
//                      + log N(a_hat | M_a, Sigma_a + Sigma kron G)
// (|Sigma^-1 kron S_xx| = |Sigma|^-3 |S_xx|^3). The data parts are computed
// once in transformed data and the tr(Sigma^-1 E) terms summed over points,
// so a point costs one 9x9 Cholesky factorisation and one triangular solve.
// Points with n_p < 3 or a near-singular S_xx (e.g. no spin in any impact)
// use the whitened form above. Both forms are exact and equal.
//
// Design groups. Points whose impacts have the same incident velocities
// (same multiset of V_in, hence the same S_xx and G) share C_g = Sigma_a +
// Sigma kron G_g, so the regular points of a group g (m_g points, mean
// least-squares operator abar_g, scatter Q_g = sum_p (a_hat_p - abar_g)
// (a_hat_p - abar_g)' = R_g R_g') contribute
//     sum_p log N(a_hat_p | M_a, C_g)
//       = -m_g/2 (9 log(2 pi) + log|C_g|)
//         - 1/2 (|L_C^-1 R_g|_F^2 + m_g |L_C^-1 (abar_g - M_a)|^2)
// with a single 9x9 Cholesky factorisation L_C of C_g per group. An impact
// campaign gives every point the same grid of incident conditions (paper
// Table 2), i.e. one group: the cost of a log-density evaluation then no
// longer grows with the number of points. With random incident conditions
// every point is its own group (K = P). The groups come from the data
// (`design`, rockpipe.bouncing.data.design_groups); transformed data
// rejects a grouping whose members do not have identical S_xx and n.
//
// Conditional posterior (exact, used in generated quantities and in
// rockpipe/bouncing/marginal.py):
//     a_p | y, M_a, Sigma_a, Sigma ~ N(K^-1 b, K^-1)
//     i.e. u | ... ~ N(B^-1 g, B^-1):  u = L_B^-T (L_B^-1 g + z), z ~ N(0, I),
//     a_p = M_a + L u.
//
// target equals that of hierarchical_suffstat.stan with the a_p integrated
// out, normalising constants of the likelihood included.
//
// Syntax: `array[N] T`; nothing newer than stanc 2.27 (compiled with stanc
// 2.35 / pystan 3.10 and stanc 2.27 / CmdStan 2.27).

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

  // Log-likelihood of the n impacts of one point given A (as in
  // hierarchical_suffstat.stan).
  real suffstat_loglik(matrix A, matrix S_xx, matrix S_yx, matrix S_yy,
                       int n, matrix Sigma_inv, real log_det_Sigma) {
    matrix[3, 3] Q = S_yy - A * S_yx' - S_yx * A' + A * S_xx * A';
    return -0.5 * n * (3 * log(2 * pi()) + log_det_Sigma)
           - 0.5 * sum(Sigma_inv .* Q);
  }

  // Kronecker product of two 3x3 matrices, U kron W (block (r, s) is
  // U[r, s] W); the precision of vec(A) (row-major) from the impacts of one
  // point is Sigma^-1 kron S_xx.
  matrix kron3(matrix U, matrix W) {
    matrix[9, 9] K;
    for (r in 1:3) {
      for (s in 1:3) {
        K[(3 * r - 2):(3 * r), (3 * s - 2):(3 * s)] = U[r, s] * W;
      }
    }
    return K;
  }

  // Cholesky factor of B = I + L' P L (see the header).
  matrix whitened_chol(matrix L_Sigma_a, matrix Sigma_inv, matrix S_xx) {
    matrix[9, 9] B = quad_form_sym(kron3(Sigma_inv, S_xx), L_Sigma_a);
    for (i in 1:9) {
      B[i, i] += 1;
    }
    return cholesky_decompose(B);
  }

  // 1 if the two matrices are identical (no abs()/fabs(): the first is not
  // in stanc 2.27 for matrices, the second was removed in 2.33).
  int same_matrix(matrix U, matrix W) {
    for (i in 1:rows(U)) {
      for (j in 1:cols(U)) {
        if (U[i, j] != W[i, j]) {
          return 0;
        }
      }
    }
    return 1;
  }

  // g = L' vec(Sigma^-1 (S_yx - M_A S_xx)) (row-major vec = to_vector of
  // the transpose).
  vector whitened_score(matrix L_Sigma_a, matrix Sigma_inv, matrix M_A,
                        matrix S_xx, matrix S_yx) {
    return L_Sigma_a' * to_vector((Sigma_inv * (S_yx - M_A * S_xx))');
  }
}

data {
  int<lower=1> P;                  // number of impact points
  array[P] int<lower=1> n;         // number of impacts of each point
  array[P] matrix[3, 3] S_xx;      // sum_k V_in V_in'
  array[P] matrix[3, 3] S_yx;      // sum_k V_re V_in'
  array[P] matrix[3, 3] S_yy;      // sum_k V_re V_re'
  int<lower=1, upper=P> K;         // number of design groups (see the header)
  array[P] int<lower=1, upper=K> design;   // design group of each point
  int<lower=0, upper=1> generate_A;        // 1: draw A_p and log_lik_point here
  // Prior settings (see docs/bouncing.md).
  vector[9] M_a_prior_mean;        // prior mean of M_a
  real<lower=0> M_a_prior_sd;      // prior sd of every entry of M_a
  real<lower=0> tau_a_prior_sd;    // half-normal scale of the sd's of vec(A)
  real<lower=0> sigma_prior_sd;    // half-normal scale of the residual sd's
  real<lower=0> lkj_eta_a;         // LKJ shape of the correlation of vec(A)
  real<lower=0> lkj_eta;           // LKJ shape of the residual correlation
}

transformed data {
  // Per-point least-squares quantities (see the header), for the fast form.
  array[P] int regular;            // 1: n_p >= 3 and S_xx well conditioned
  array[P] vector[9] a_hat;        // row-major vec(S_yx S_xx^-1) (regular points; else 0)
  // Per design group g: its first point, number of regular members m_g,
  // mean abar_g and scatter factor R_g of their a_hat (R_g R_g' = Q_g).
  array[K] int first;
  array[K] int m;
  array[K] vector[9] a_bar;
  array[K] matrix[9, 9] R_Q;
  // to_vector(Sigma kron G_g) = KG[g] * to_vector(Sigma) (column-major vecs):
  // one data-by-parameter product per group instead of 81 scalar products.
  array[K] matrix[81, 9] KG;
  array[K] matrix[3, 3] G;         // S_xx^-1 of the group (regular groups; else 0)
  matrix[3, 3] E_sum = rep_matrix(0, 3, 3);   // sum of the residual scatters
  real n_reg_minus_3 = 0;          // sum over regular points of n_p - 3
  real lp_const = 0;               // data-only part of the log-likelihood
  for (g in 1:K) {
    first[g] = 0;
    m[g] = 0;
  }
  for (p in 1:P) {
    int g = design[p];
    if (first[g] == 0) {
      vector[3] ev = eigenvalues_sym(S_xx[p]);  // ascending
      first[g] = p;
      G[g] = rep_matrix(0, 3, 3);
      KG[g] = rep_matrix(0, 81, 9);
      if (n[p] >= 3 && ev[3] > 0 && ev[1] > 1e-8 * ev[3]) {
        matrix[3, 3] Gi = inverse_spd(S_xx[p]);
        G[g] = 0.5 * (Gi + Gi');
        for (r in 1:3) {
          for (c in 1:3) {
            for (i in 1:3) {
              for (j in 1:3) {
                // (Sigma kron G)[3(r-1)+i, 3(c-1)+j] = Sigma[r, c] G[i, j]
                KG[g][3 * (r - 1) + i + 9 * (3 * (c - 1) + j - 1), r + 3 * (c - 1)] = G[g][i, j];
              }
            }
          }
        }
      }
    } else if (n[p] != n[first[g]] || !same_matrix(S_xx[p], S_xx[first[g]])) {
      reject("design: points ", first[g], " and ", p, " are in one design group but have different n or S_xx");
    }
  }
  for (p in 1:P) {
    int g = design[p];
    regular[p] = !same_matrix(G[g], rep_matrix(0, 3, 3));
    a_hat[p] = rep_vector(0, 9);
    if (regular[p]) {
      matrix[3, 3] E = S_yy[p] - S_yx[p] * G[g] * S_yx[p]';
      a_hat[p] = to_vector((S_yx[p] * G[g])');
      E_sum += 0.5 * (E + E');
      n_reg_minus_3 += n[p] - 3;
      lp_const += -0.5 * (3 * n[p] - 9) * log(2 * pi()) - 1.5 * log_determinant(S_xx[p]);
      m[g] += 1;
    }
  }
  for (g in 1:K) {
    matrix[9, 9] Q = rep_matrix(0, 9, 9);
    a_bar[g] = rep_vector(0, 9);
    for (p in 1:P) {
      if (design[p] == g && regular[p]) {
        a_bar[g] += a_hat[p] / m[g];
      }
    }
    for (p in 1:P) {
      if (design[p] == g && regular[p]) {
        Q += (a_hat[p] - a_bar[g]) * (a_hat[p] - a_bar[g])';
      }
    }
    // Q is positive semi-definite, of rank < m_g (0 for a single point):
    // a factor from its eigen-decomposition, clipping round-off negatives.
    if (m[g] > 1) {
      Q = 0.5 * (Q + Q');
      vector[9] lambda = eigenvalues_sym(Q);
      for (i in 1:9) {
        lambda[i] = lambda[i] > 0 ? sqrt(lambda[i]) : 0;
      }
      R_Q[g] = diag_post_multiply(eigenvectors_sym(Q), lambda);
    } else {
      R_Q[g] = rep_matrix(0, 9, 9);
    }
  }
}

parameters {
  // Same names and order as hierarchical_suffstat.stan, without `a`.
  vector[9] M_a;                          // mean of vec(A_p)
  vector<lower=0>[9] tau_a;               // sd's of vec(A_p)
  cholesky_factor_corr[9] L_a;            // Cholesky factor of corr(vec(A_p))
  vector<lower=0>[3] sigma;               // residual sd's of V_re components
  cholesky_factor_corr[3] L_e;            // Cholesky factor of residual corr
}

model {
  matrix[9, 9] L_Sigma_a = diag_pre_multiply(tau_a, L_a);
  matrix[3, 3] L_Sigma = diag_pre_multiply(sigma, L_e);
  matrix[3, 3] Sigma_inv = chol2inv(L_Sigma);
  real log_det_Sigma = 2 * sum(log(diagonal(L_Sigma)));
  matrix[3, 3] M_A = vec_to_A(M_a);

  // Priors (as in hierarchical_suffstat.stan).
  M_a ~ normal(M_a_prior_mean, M_a_prior_sd);
  tau_a ~ normal(0, tau_a_prior_sd);      // half-normal (lower bound 0)
  L_a ~ lkj_corr_cholesky(lkj_eta_a);
  sigma ~ normal(0, sigma_prior_sd);      // half-normal
  L_e ~ lkj_corr_cholesky(lkj_eta);

  // Marginal likelihood in closed form: the Sigma-only parts of the
  // regular points summed, then a_hat_p ~ N(M_a, Sigma_a + Sigma kron G_g)
  // for the regular points of each design group g (one factorisation per
  // group); the other points one by one in the whitened form.
  {
    matrix[9, 9] Sigma_a = multiply_lower_tri_self_transpose(L_Sigma_a);
    vector[9] vec_Sigma = to_vector(multiply_lower_tri_self_transpose(L_Sigma));
    target += lp_const - 0.5 * n_reg_minus_3 * log_det_Sigma - 0.5 * sum(Sigma_inv .* E_sum);
    for (g in 1:K) {
      if (m[g] > 0) {
        matrix[9, 9] L_C = cholesky_decompose(Sigma_a + to_matrix(KG[g] * vec_Sigma, 9, 9));
        if (m[g] == 1) {
          target += multi_normal_cholesky_lpdf(a_bar[g] | M_a, L_C);
        } else {
          target += -m[g] * (4.5 * log(2 * pi()) + sum(log(diagonal(L_C))))
                    - 0.5 * (dot_self(to_vector(mdivide_left_tri_low(L_C, R_Q[g])))
                             + m[g] * dot_self(mdivide_left_tri_low(L_C, a_bar[g] - M_a)));
        }
      }
    }
    for (p in 1:P) {
      if (!regular[p]) {
        matrix[9, 9] L_B = whitened_chol(L_Sigma_a, Sigma_inv, S_xx[p]);
        vector[9] w = mdivide_left_tri_low(L_B, whitened_score(L_Sigma_a, Sigma_inv, M_A, S_xx[p], S_yx[p]));
        target += suffstat_loglik(M_A, S_xx[p], S_yx[p], S_yy[p], n[p], Sigma_inv, log_det_Sigma)
                  + 0.5 * dot_self(w) - sum(log(diagonal(L_B)));
      }
    }
  }
}

generated quantities {
  // vec(A_p), drawn exactly from p(a_p | y_p, M_a, Sigma_a, Sigma), and the
  // marginal log-likelihood of each point, log p(y_p | M_a, Sigma_a, Sigma)
  // (A_p integrated out: the integrand for leave-one-point-out LOO; NB: the
  // centred programs store log p(y_p | A_p, Sigma) under the same name).
  // Only with generate_A = 1: PyStan spends more time decoding these
  // 10 P values per draw than NUTS spends sampling, so rockpipe's default
  // (generate_A = 0) draws the same conditional in numpy after sampling
  // (rockpipe.bouncing.marginal). Sigma_a, Omega_a, Sigma, Omega are
  // likewise computed from tau_a, L_a, sigma, L_e outside Stan.
  array[generate_A ? P : 0] vector[9] a;
  vector[generate_A ? P : 0] log_lik_point;
  if (generate_A) {
    matrix[9, 9] L_Sigma_a = diag_pre_multiply(tau_a, L_a);
    matrix[3, 3] L_Sigma = diag_pre_multiply(sigma, L_e);
    matrix[3, 3] Sigma_inv = chol2inv(L_Sigma);
    real log_det_Sigma = 2 * sum(log(diagonal(L_Sigma)));
    matrix[3, 3] M_A = vec_to_A(M_a);
    // B depends on the point through S_xx only: one factorisation per group.
    array[K] matrix[9, 9] L_B_group;
    for (g in 1:K) {
      L_B_group[g] = whitened_chol(L_Sigma_a, Sigma_inv, S_xx[first[g]]);
    }
    for (p in 1:P) {
      matrix[9, 9] L_B = L_B_group[design[p]];
      vector[9] w = mdivide_left_tri_low(L_B, whitened_score(L_Sigma_a, Sigma_inv, M_A, S_xx[p], S_yx[p]));
      vector[9] z;
      vector[9] u;
      for (i in 1:9) {
        z[i] = normal_rng(0, 1);
      }
      // u = L_B^-T (w + z): solve L_B' u = w + z.
      u = mdivide_right_tri_low((w + z)', L_B)';
      a[p] = M_a + L_Sigma_a * u;
      log_lik_point[p] = suffstat_loglik(M_A, S_xx[p], S_yx[p], S_yy[p], n[p], Sigma_inv, log_det_Sigma)
                         + 0.5 * dot_self(w) - sum(log(diagonal(L_B)));
    }
  }
}
