// Classical bouncing model (Bourrier et al., eq. 12) with restitution
// coefficients that vary from point to point:
//     v_x_re = R_t[p] v_x_in + e_x,   e_x ~ N(0, s_x)
//     v_y_re = R_n[p] v_y_in + e_y,   e_y ~ N(0, s_y)
//     R_t[p] ~ N(mu_t, sigma_t),     R_n[p] ~ N(mu_n, sigma_n)
// The rotation is ignored, as in the classical model. R_n carries the sign
// convention of the data: with v_y_in < 0 (downwards) and v_y_re > 0 it is
// negative; |R_n| is the usual normal restitution coefficient.
// Centred parametrisation: with tens of impacts per point each R_t[p], R_n[p]
// is pinned down by its own data far more tightly than by sigma_t, sigma_n
// (a non-centred version mixed badly on such data: R-hat 1.04 for sigma_t).
// Syntax: nothing newer than stanc 2.27.

data {
  int<lower=1> P;                          // number of impact points
  int<lower=1> N;                          // number of impacts
  array[N] int<lower=1, upper=P> point;    // impact point of each impact
  vector[N] vx_in;                         // incident tangential velocity
  vector[N] vy_in;                         // incident normal velocity
  vector[N] vx_re;                         // reflected tangential velocity
  vector[N] vy_re;                         // reflected normal velocity
  real<lower=0> R_prior_sd;                // prior sd of mu_t and mu_n (mean 0)
  real<lower=0> tau_prior_sd;              // half-normal scale of sigma_t, sigma_n
  real<lower=0> s_prior_sd;                // half-normal scale of s_x, s_y
}

parameters {
  real mu_t;                               // mean tangential coefficient
  real mu_n;                               // mean normal coefficient
  real<lower=0> sigma_t;                   // between-point sd of R_t
  real<lower=0> sigma_n;                   // between-point sd of R_n
  vector[P] R_t;                           // per-point tangential coefficient
  vector[P] R_n;                           // per-point normal coefficient
  real<lower=0> s_x;                       // residual sd of v_x_re
  real<lower=0> s_y;                       // residual sd of v_y_re
}

model {
  // Priors.
  mu_t ~ normal(0, R_prior_sd);
  mu_n ~ normal(0, R_prior_sd);
  sigma_t ~ normal(0, tau_prior_sd);
  sigma_n ~ normal(0, tau_prior_sd);
  s_x ~ normal(0, s_prior_sd);
  s_y ~ normal(0, s_prior_sd);
  // Population distribution of the per-point coefficients.
  R_t ~ normal(mu_t, sigma_t);
  R_n ~ normal(mu_n, sigma_n);
  // Likelihood (vectorised over impacts).
  vx_re ~ normal(R_t[point] .* vx_in, s_x);
  vy_re ~ normal(R_n[point] .* vy_in, s_y);
}

generated quantities {
  // Pointwise log-likelihood per impact (both components), for LOO.
  vector[N] log_lik;
  for (k in 1:N) {
    log_lik[k] = normal_lpdf(vx_re[k] | R_t[point[k]] * vx_in[k], s_x)
                 + normal_lpdf(vy_re[k] | R_n[point[k]] * vy_in[k], s_y);
  }
}
