/* The fused Kalman filter forward pass, for one storage type.
 *
 * Included by kernels.c twice, with REAL (the storage type of every input and output) and FN
 * (the function's name) defined: once for float, once for double. Arithmetic is in double
 * whatever REAL is. The maths is that of lgssm_ppl.kalman's sequential path (Joseph-form
 * update of N(C z, R / alpha); alpha = 0 skips the update exactly), one sequence at a time,
 * with every small product written out as loops: no per-operation dispatch at all.
 *
 * Every matrix argument is row-major in its last two dimensions; ``sXn`` / ``sXk`` are the
 * element strides of its batch and time axes (0 where it is broadcast or constant in time).
 * B, u and alpha may be NULL. Outputs are contiguous: ll (N), ms / pms (N, T, Dz),
 * Ps / pPs (N, T, Dz, Dz).
 *
 * Returns 0, or 1 + n * T + k for the first (sequence n, step k) whose innovation covariance
 * alpha C P C^T + R was not positive-definite (the outputs are then incomplete).
 */

long FN(long N, long T, long Dz, long Da, long Du,
       const REAL *A, long sAn, long sAk,
       const REAL *B, long sBn, long sBk,
       const REAL *u, long sun, long suk,
       const REAL *C, long sCn, long sCk,
       const REAL *R, long sRn, long sRk,
       const REAL *Q, long sQn,
       const REAL *m0, long smn,
       const REAL *P0, long sPn,
       const REAL *a, long san, long sak,
       const REAL *alpha, long sln, long slk,
       REAL *ll_out, REAL *ms, REAL *Ps, REAL *pms, REAL *pPs)
{
    double m[KF_MAX], mn[KF_MAX], r[KF_MAX], y[KF_MAX];
    double P[KF_MAX * KF_MAX], W[KF_MAX * KF_MAX], Pn[KF_MAX * KF_MAX];
    double M[KF_MAX * KF_MAX], PCt[KF_MAX * KF_MAX], Kt[KF_MAX * KF_MAX];
    double S[KF_MAX * KF_MAX], L[KF_MAX * KF_MAX];
    long n, k, i, j, l;

    for (n = 0; n < N; n++) {
        double ll = 0.0;
        for (i = 0; i < Dz; i++) m[i] = (double)m0[n * smn + i];
        for (i = 0; i < Dz * Dz; i++) P[i] = (double)P0[n * sPn + i];
        for (k = 0; k < T; k++) {
            if (k > 0) {
                /* m' = A m + B u,  P' = A P A^T + Q */
                const REAL *Ak = A + n * sAn + (k - 1) * sAk;
                const REAL *Qn = Q + n * sQn;
                for (i = 0; i < Dz; i++) {
                    double s = 0.0;
                    for (j = 0; j < Dz; j++) s += (double)Ak[i * Dz + j] * m[j];
                    if (B != NULL) {
                        const REAL *Bk = B + n * sBn + (k - 1) * sBk;
                        const REAL *uk = u + n * sun + (k - 1) * suk;
                        for (l = 0; l < Du; l++) s += (double)Bk[i * Du + l] * (double)uk[l];
                    }
                    mn[i] = s;
                }
                for (i = 0; i < Dz; i++) m[i] = mn[i];
                for (i = 0; i < Dz; i++)
                    for (j = 0; j < Dz; j++) {
                        double s = 0.0;
                        for (l = 0; l < Dz; l++) s += (double)Ak[i * Dz + l] * P[l * Dz + j];
                        W[i * Dz + j] = s;
                    }
                for (i = 0; i < Dz; i++)
                    for (j = 0; j <= i; j++) {
                        double s = 0.0;
                        for (l = 0; l < Dz; l++) s += W[i * Dz + l] * (double)Ak[j * Dz + l];
                        s += 0.5 * ((double)Qn[i * Dz + j] + (double)Qn[j * Dz + i]);
                        P[i * Dz + j] = s;
                        P[j * Dz + i] = s;
                    }
            }
            {
                REAL *pm = pms + (n * T + k) * Dz, *pP = pPs + (n * T + k) * Dz * Dz;
                for (i = 0; i < Dz; i++) pm[i] = (REAL)m[i];
                for (i = 0; i < Dz * Dz; i++) pP[i] = (REAL)P[i];
            }
            {
                double al = alpha != NULL ? (double)alpha[n * sln + k * slk] : 1.0;
                if (al > 0.0) {
                    const REAL *Ck = C + n * sCn + k * sCk;
                    const REAL *Rk = R + n * sRn + k * sRk;
                    const REAL *ak = a + n * san + k * sak;
                    double logdet = 0.0, quad = 0.0;
                    /* PCt = P C^T (Dz x Da) */
                    for (i = 0; i < Dz; i++)
                        for (j = 0; j < Da; j++) {
                            double s = 0.0;
                            for (l = 0; l < Dz; l++) s += P[i * Dz + l] * (double)Ck[j * Dz + l];
                            PCt[i * Da + j] = s;
                        }
                    /* S' = alpha C P C^T + R (Da x Da), symmetric */
                    for (i = 0; i < Da; i++)
                        for (j = 0; j <= i; j++) {
                            double s = 0.0;
                            for (l = 0; l < Dz; l++) s += (double)Ck[i * Dz + l] * PCt[l * Da + j];
                            s = al * s + 0.5 * ((double)Rk[i * Da + j] + (double)Rk[j * Da + i]);
                            S[i * Da + j] = s;
                            S[j * Da + i] = s;
                        }
                    /* S' = L L^T */
                    for (j = 0; j < Da; j++) {
                        double d = S[j * Da + j];
                        for (l = 0; l < j; l++) d -= L[j * Da + l] * L[j * Da + l];
                        if (!(d > 0.0) || !isfinite(d)) return 1 + n * T + k;
                        d = sqrt(d);
                        L[j * Da + j] = d;
                        logdet += 2.0 * log(d);
                        for (i = j + 1; i < Da; i++) {
                            double s = S[i * Da + j];
                            for (l = 0; l < j; l++) s -= L[i * Da + l] * L[j * Da + l];
                            L[i * Da + j] = s / d;
                        }
                    }
                    /* r = a - C m, y = L^{-1} r, quad = r^T S'^{-1} r */
                    for (i = 0; i < Da; i++) {
                        double s = (double)ak[i];
                        for (l = 0; l < Dz; l++) s -= (double)Ck[i * Dz + l] * m[l];
                        r[i] = s;
                    }
                    for (i = 0; i < Da; i++) {
                        double s = r[i];
                        for (l = 0; l < i; l++) s -= L[i * Da + l] * y[l];
                        y[i] = s / L[i * Da + i];
                        quad += y[i] * y[i];
                    }
                    ll += -0.5 * (Da * KF_LOG_2PI + logdet - Da * log(al) + al * quad);
                    /* Kt = P C^T S'^{-1}: each row solves S' x = (P C^T)_i by two substitutions */
                    for (i = 0; i < Dz; i++) {
                        double *x = Kt + i * Da;
                        for (j = 0; j < Da; j++) {
                            double s = PCt[i * Da + j];
                            for (l = 0; l < j; l++) s -= L[j * Da + l] * x[l];
                            x[j] = s / L[j * Da + j];
                        }
                        for (j = Da - 1; j >= 0; j--) {
                            double s = x[j];
                            for (l = j + 1; l < Da; l++) s -= L[l * Da + j] * x[l];
                            x[j] = s / L[j * Da + j];
                        }
                    }
                    /* m+ = m + Kt alpha r */
                    for (i = 0; i < Dz; i++) {
                        double s = 0.0;
                        for (j = 0; j < Da; j++) s += Kt[i * Da + j] * r[j];
                        m[i] += al * s;
                    }
                    /* Joseph form: M = I - alpha Kt C, P+ = M P M^T + alpha Kt R Kt^T */
                    for (i = 0; i < Dz; i++)
                        for (j = 0; j < Dz; j++) {
                            double s = 0.0;
                            for (l = 0; l < Da; l++) s += Kt[i * Da + l] * (double)Ck[l * Dz + j];
                            M[i * Dz + j] = (i == j ? 1.0 : 0.0) - al * s;
                        }
                    for (i = 0; i < Dz; i++)
                        for (j = 0; j < Dz; j++) {
                            double s = 0.0;
                            for (l = 0; l < Dz; l++) s += M[i * Dz + l] * P[l * Dz + j];
                            W[i * Dz + j] = s;
                        }
                    /* reuse PCt for Kt R (Dz x Da) */
                    for (i = 0; i < Dz; i++)
                        for (j = 0; j < Da; j++) {
                            double s = 0.0;
                            for (l = 0; l < Da; l++) s += Kt[i * Da + l] * (double)Rk[l * Da + j];
                            PCt[i * Da + j] = s;
                        }
                    for (i = 0; i < Dz; i++)
                        for (j = 0; j <= i; j++) {
                            double s = 0.0, t = 0.0;
                            for (l = 0; l < Dz; l++) s += W[i * Dz + l] * M[j * Dz + l];
                            for (l = 0; l < Da; l++) t += PCt[i * Da + l] * Kt[j * Da + l];
                            Pn[i * Dz + j] = s + al * t;
                        }
                    for (i = 0; i < Dz; i++)
                        for (j = 0; j <= i; j++) {
                            P[i * Dz + j] = Pn[i * Dz + j];
                            P[j * Dz + i] = Pn[i * Dz + j];
                        }
                }
            }
            {
                REAL *fm = ms + (n * T + k) * Dz, *fP = Ps + (n * T + k) * Dz * Dz;
                for (i = 0; i < Dz; i++) fm[i] = (REAL)m[i];
                for (i = 0; i < Dz * Dz; i++) fP[i] = (REAL)P[i];
            }
        }
        ll_out[n] = (REAL)ll;
    }
    return 0;
}
