/* The mean-only open-loop rollout of the GRU dynamics (lgssm_ppl.dynamics.rollout with
 * cov=None), for one storage type: what the MPC linearises around (eq. 14).
 *
 * Included by kernels.c with REAL and FN defined. Arithmetic is in double. Per step k, for
 * each sequence n, exactly as _GRUDynamics.step then the mean update:
 *     x  = [a or z, u_k]                     (a when reads_a, the GRU-measurement plugin)
 *     h  = GRUCell(x, h)                     (PyTorch's gate order r, z, n)
 *     w  = softmax(W_l h + b_l)
 *     A, B, C = sum_i w_i (A_i, B_i, C_i)    (eq. 7)
 *     z  = A z + B u_k,  a = C z
 * Weights are passed transposed (WihT (In, 3H), WhhT (H, 3H), WlT (H, K)) so the inner loops
 * run along contiguous rows and vectorise. Every array is contiguous. ``work`` holds
 * 8 H + K + 2 (Dz + Da) + In doubles (its first 6 H hold REALs).
 *
 * Outputs: means (N, T, Dz), a_means (N, T, Da), A_out (N, T, Dz, Dz), B_out (N, T, Dz, Du),
 * C_out (N, T, Da, Dz) (the C that gave a_means), h_out (N, H), a_out (N, Da) (the final state).
 */

void FN(long N, long T, long Dz, long Da, long Du, long H, long K, long reads_a,
        const REAL *z0, const REAL *a0, const REAL *h0, const REAL *u,
        const REAL *WihT, const REAL *bih, const REAL *WhhT, const REAL *bhh,
        const REAL *WlT, const REAL *bl,
        const REAL *Ab, const REAL *Bb, const REAL *Cb,
        REAL *means, REAL *a_means, REAL *A_out, REAL *B_out, REAL *C_out, REAL *h_out,
        REAL *a_out,
        double *work)
{
    long In = (reads_a ? Da : Dz) + Du;
    /* the two GRU mat-vecs accumulate in the storage type, as torch's GEMM does (so float
     * vectorises twice as wide); everything after them in double */
    REAL *gi = (REAL *)work, *gh = gi + 3 * H;
    double *h = work + 6 * H, *hn = h + H, *w = hn + H;
    double *z = w + K, *zn = z + Dz, *a = zn + Dz, *an = a + Da, *x = an + Da;
    long n, k, i, j, l;

    for (n = 0; n < N; n++) {
        for (i = 0; i < Dz; i++) z[i] = (double)z0[n * Dz + i];
        for (i = 0; i < Da; i++) a[i] = (double)a0[n * Da + i];
        for (i = 0; i < H; i++) h[i] = (double)h0[n * H + i];
        for (k = 0; k < T; k++) {
            const REAL *uk = u + (n * T + k) * Du;
            REAL *Ak = A_out + (n * T + k) * Dz * Dz, *Bk = B_out + (n * T + k) * Dz * Du;
            REAL *Ck = C_out + (n * T + k) * Da * Dz;
            double mx, total;
            /* x = [a or z, u] */
            if (reads_a) for (i = 0; i < Da; i++) x[i] = a[i];
            else for (i = 0; i < Dz; i++) x[i] = z[i];
            for (i = 0; i < Du; i++) x[In - Du + i] = (double)uk[i];
            /* gi = W_ih x + b_ih, gh = W_hh h + b_hh, as axpys over the transposed weights */
            for (j = 0; j < 3 * H; j++) { gi[j] = bih[j]; gh[j] = bhh[j]; }
            for (l = 0; l < In; l++) {
                const REAL *row = WihT + l * 3 * H;
                REAL xl = (REAL)x[l];
                for (j = 0; j < 3 * H; j++) gi[j] += row[j] * xl;
            }
            for (l = 0; l < H; l++) {
                const REAL *row = WhhT + l * 3 * H;
                REAL hl = (REAL)h[l];
                for (j = 0; j < 3 * H; j++) gh[j] += row[j] * hl;
            }
            /* r, z gates; n = tanh(gi_n + r (gh_n)); h' = (1 - z) n + z h */
            for (j = 0; j < H; j++) {
                double r = 1.0 / (1.0 + exp(-((double)gi[j] + (double)gh[j])));
                double zg = 1.0 / (1.0 + exp(-((double)gi[H + j] + (double)gh[H + j])));
                double nn = tanh((double)gi[2 * H + j] + r * (double)gh[2 * H + j]);
                hn[j] = (1.0 - zg) * nn + zg * h[j];
            }
            for (j = 0; j < H; j++) h[j] = hn[j];
            /* w = softmax(W_l h + b_l) */
            for (j = 0; j < K; j++) w[j] = (double)bl[j];
            for (l = 0; l < H; l++) {
                const REAL *row = WlT + l * K;
                double hl = h[l];
                for (j = 0; j < K; j++) w[j] += (double)row[j] * hl;
            }
            mx = w[0];
            for (j = 1; j < K; j++) if (w[j] > mx) mx = w[j];
            total = 0.0;
            for (j = 0; j < K; j++) { w[j] = exp(w[j] - mx); total += w[j]; }
            for (j = 0; j < K; j++) w[j] /= total;
            /* z' = A z + B u with A, B mixed from the bases; a' = C z' */
            for (i = 0; i < Dz; i++) zn[i] = 0.0;
            for (i = 0; i < Dz * Dz; i++) {
                double s = 0.0;
                for (j = 0; j < K; j++) s += w[j] * (double)Ab[j * Dz * Dz + i];
                Ak[i] = (REAL)s;
                zn[i / Dz] += s * z[i % Dz];
            }
            for (i = 0; i < Dz * Du; i++) {
                double s = 0.0;
                for (j = 0; j < K; j++) s += w[j] * (double)Bb[j * Dz * Du + i];
                Bk[i] = (REAL)s;
                zn[i / Du] += s * (double)uk[i % Du];
            }
            for (i = 0; i < Dz; i++) z[i] = zn[i];
            for (i = 0; i < Da; i++) an[i] = 0.0;
            for (i = 0; i < Da * Dz; i++) {
                double s = 0.0;
                for (j = 0; j < K; j++) s += w[j] * (double)Cb[j * Da * Dz + i];
                Ck[i] = (REAL)s;
                an[i / Dz] += s * z[i % Dz];
            }
            for (i = 0; i < Da; i++) a[i] = an[i];
            for (i = 0; i < Dz; i++) means[(n * T + k) * Dz + i] = (REAL)z[i];
            for (i = 0; i < Da; i++) a_means[(n * T + k) * Da + i] = (REAL)a[i];
        }
        for (i = 0; i < H; i++) h_out[n * H + i] = (REAL)h[i];
        for (i = 0; i < Da; i++) a_out[n * Da + i] = (REAL)a[i];
    }
}
