/* The log-marginal of the gru_filtered dynamics' Kalman filter and its analytic adjoint.
 *
 * Included once by kernels.c. Storage and arithmetic are double. The maths is that of
 * lgssm_ppl.filtering.filter_sequential with lgssm_ppl.dynamics.GRUFilteredDynamics (eqs. 3, 4,
 * 7, 9, 12): frame 0 takes C_0 from the GRU on the learned initial input (h = 0) and updates
 * N(m0, P0); frame k >= 1 runs the GRU cell on [m_{k-1|k-1}, u_{k-1}], mixes A, B, C_k from the
 * softmax weights, predicts and updates with a_k ~ N(C_k z, R / alpha_k). The update is written
 * as P+ = P - alpha K' G^T with G = P C^T, K' = G S'^{-1}, S' = alpha C P C^T + R: the same
 * function as the torch path's Joseph form, so the same derivatives.
 *
 * gru_filter_fwd writes ll (N) and the tape (filtered means ms (N, T, Dz), covariances
 * Ps (N, T, Dz, Dz), hidden states hs (N, T, H) and the cells' gates (N, T, 4H + K));
 * gru_filter_bwd reads the tape, recomputes each frame's Kalman step and runs its adjoint
 * backwards in time: per-sequence gradients of a and u, the per-frame adjoints of the GRU's
 * pre-activations dgi, dgh (N, T, 3H) and logits dl (N, T, K), whose outer products with the
 * inputs the caller sums into the GRU's weight gradients, and the gradients of the rest
 * summed over the N sequences into the (zeroed) buffers.
 * Weights: Wih (3H, In), WihT (In, 3H), bih (3H), Whh (3H, H), WhhT (H, 3H), bhh (3H),
 * Wl (K, H), WlT (H, K), bl (K), x0 (In), bases Ab (K, Dz, Dz), Bb (K, Dz, Du), Cb (K, Da, Dz),
 * Q (Dz, Dz), R (Da, Da), m0 (Dz), P0 (Dz, Dz); In = Dz + Du; gate order r, z, n as torch's GRU.
 * Both return 0, or 1 + n * T + k for the first (sequence n, frame k) whose S' has no Cholesky
 * factor; -1 where memory ran out.
 */
#include <stdlib.h>
#include <string.h>

typedef struct {
    long Dz, Da, Du, H, K, In;
    const double *Wih, *WihT, *bih, *Whh, *WhhT, *bhh, *Wl, *WlT, *bl, *x0;
    const double *Ab, *Bb, *Cb, *Q, *R, *m0, *P0;
} GFNet;

typedef struct {  /* one frame's intermediates */
    double *x, *gi, *gh, *r, *z, *n, *hn, *w, *A, *B, *C, *mp, *Pp, *S, *Si, *res, *G, *Kt;
    double *mf, *Pf, *t1, *t2;
    double al, ll;
} GFFrame;

static double *gf_take(double **cur, long n) { double *p = *cur; *cur += n; return p; }

static long gf_frame_size(const GFNet *c) {
    long Dz = c->Dz, Da = c->Da, H = c->H;
    return c->In + 6 * H + 3 * H + H + H + H + c->K + Dz * Dz + Dz * c->Du + Da * Dz + Dz
           + Dz * Dz + 2 * Da * Da + Da + 2 * Dz * Da + Dz + Dz * Dz
           + 2 * (Dz + Da) * (Dz + Da);
}

static void gf_frame_init(const GFNet *c, GFFrame *f, double *buf) {
    long Dz = c->Dz, Da = c->Da, H = c->H, M = (Dz + Da) * (Dz + Da);
    f->x = gf_take(&buf, c->In); f->gi = gf_take(&buf, 3 * H); f->gh = gf_take(&buf, 3 * H);
    f->r = gf_take(&buf, H); f->z = gf_take(&buf, H); f->n = gf_take(&buf, H);
    f->hn = gf_take(&buf, H); f->w = gf_take(&buf, c->K); f->A = gf_take(&buf, Dz * Dz);
    f->B = gf_take(&buf, Dz * c->Du); f->C = gf_take(&buf, Da * Dz); f->mp = gf_take(&buf, Dz);
    f->Pp = gf_take(&buf, Dz * Dz); f->S = gf_take(&buf, Da * Da); f->Si = gf_take(&buf, Da * Da);
    f->res = gf_take(&buf, Da); f->G = gf_take(&buf, Dz * Da); f->Kt = gf_take(&buf, Dz * Da);
    f->mf = gf_take(&buf, Dz); f->Pf = gf_take(&buf, Dz * Dz);
    f->t1 = gf_take(&buf, M); f->t2 = gf_take(&buf, M);
}

static double gf_sigmoid(double v) { return 1.0 / (1.0 + exp(-v)); }

/* A, B, C = sum_j w_j (A_j, B_j, C_j) */
static void gf_mix(const GFNet *c, GFFrame *f) {
    long nA = c->Dz * c->Dz, nB = c->Dz * c->Du, nC = c->Da * c->Dz, i, j;
    memset(f->A, 0, nA * sizeof(double));
    memset(f->B, 0, nB * sizeof(double));
    memset(f->C, 0, nC * sizeof(double));
    for (j = 0; j < c->K; j++) {
        const double wj = f->w[j];
        for (i = 0; i < nA; i++) f->A[i] += wj * c->Ab[j * nA + i];
        for (i = 0; i < nB; i++) f->B[i] += wj * c->Bb[j * nB + i];
        for (i = 0; i < nC; i++) f->C[i] += wj * c->Cb[j * nC + i];
    }
}

/* out[j] += sum_i v[i] M[i, j] for M (rows x cols) row-major: rows taken eight at a time, so
 * that each pass over out does eight multiply-adds per load and store. */
static void gf_gemv_t(double *restrict out, const double *restrict M, const double *restrict v,
                      long rows, long cols) {
    long i = 0, j;
    for (; i + 8 <= rows; i += 8) {
        const double *r = M + i * cols;
        const double v0 = v[i], v1 = v[i + 1], v2 = v[i + 2], v3 = v[i + 3];
        const double v4 = v[i + 4], v5 = v[i + 5], v6 = v[i + 6], v7 = v[i + 7];
        for (j = 0; j < cols; j++)
            out[j] += v0 * r[j] + v1 * r[cols + j] + v2 * r[2 * cols + j] + v3 * r[3 * cols + j]
                      + v4 * r[4 * cols + j] + v5 * r[5 * cols + j] + v6 * r[6 * cols + j]
                      + v7 * r[7 * cols + j];
    }
    for (; i < rows; i++) {
        const double vi = v[i], *r = M + i * cols;
        for (j = 0; j < cols; j++) out[j] += vi * r[j];
    }
}

/* GRU cell on f->x from h (NULL: zeros), then the softmax weights and the mixed A, B, C. */
static void gf_gru(const GFNet *c, GFFrame *f, const double *h) {
    long H = c->H, K = c->K, i, j, G3 = 3 * H;
    memcpy(f->gi, c->bih, G3 * sizeof(double));
    memcpy(f->gh, c->bhh, G3 * sizeof(double));
    gf_gemv_t(f->gi, c->WihT, f->x, c->In, G3);
    if (h != NULL) gf_gemv_t(f->gh, c->WhhT, h, H, G3);
    for (j = 0; j < H; j++) {
        double hp = h != NULL ? h[j] : 0.0;
        f->r[j] = gf_sigmoid(f->gi[j] + f->gh[j]);
        f->z[j] = gf_sigmoid(f->gi[H + j] + f->gh[H + j]);
        f->n[j] = tanh(f->gi[2 * H + j] + f->r[j] * f->gh[2 * H + j]);
        f->hn[j] = (1.0 - f->z[j]) * f->n[j] + f->z[j] * hp;
    }
    {
        double top, sum = 0.0;
        for (j = 0; j < K; j++) f->w[j] = c->bl[j];
        gf_gemv_t(f->w, c->WlT, f->hn, H, K);
        top = f->w[0];
        for (j = 1; j < K; j++) if (f->w[j] > top) top = f->w[j];
        for (j = 0; j < K; j++) { f->w[j] = exp(f->w[j] - top); sum += f->w[j]; }
        for (j = 0; j < K; j++) f->w[j] /= sum;
    }
    gf_mix(c, f);
}

/* out (r x c) = X (r x l) Y (l x c), with X transposed (stored l x r) where tx, Y where ty */
static void gf_mm(double *out, const double *X, const double *Y, long r, long l, long cc,
                  int tx, int ty, double scale, int add) {
    long i, j, q;
    for (i = 0; i < r; i++)
        for (j = 0; j < cc; j++) {
            double s = 0.0;
            for (q = 0; q < l; q++)
                s += (tx ? X[q * r + i] : X[i * l + q]) * (ty ? Y[j * l + q] : Y[q * cc + j]);
            out[i * cc + j] = add ? out[i * cc + j] + scale * s : scale * s;
        }
}

/* The GRU cell of a frame: run (replay = 0: recording gates r, z, n, W_hn h + b_hn and the
 * weights w, 4H + K values, and hn) or read back from that record (replay = 1). */
static void gf_cell(const GFNet *c, GFFrame *f, const double *h, double *gates, double *hn,
                    int replay) {
    long H = c->H;
    double *parts[4] = {f->r, f->z, f->n, f->gh + 2 * H};
    int i;
    if (!replay) gf_gru(c, f, h);
    for (i = 0; i < 4; i++) {
        if (replay) memcpy(parts[i], gates + i * H, H * sizeof(double));
        else memcpy(gates + i * H, parts[i], H * sizeof(double));
    }
    if (replay) {
        memcpy(f->w, gates + 4 * H, c->K * sizeof(double));
        memcpy(f->hn, hn, H * sizeof(double));
        gf_mix(c, f);
    } else {
        memcpy(gates + 4 * H, f->w, c->K * sizeof(double));
        memcpy(hn, f->hn, H * sizeof(double));
    }
}

/* Frame k forward from the previous filtered (m, P) and hidden h (unused at k = 0), its GRU
 * cell run or replayed (gf_cell) with the record ``gates``, ``hn``. */
static int gf_forward_frame(const GFNet *c, GFFrame *f, long k, const double *m, const double *P,
                            const double *h, const double *u, const double *a, double al,
                            double *gates, double *hn, int replay) {
    long Dz = c->Dz, Da = c->Da, Du = c->Du, i, j, q;
    if (k == 0) {
        memcpy(f->x, c->x0, c->In * sizeof(double));
        gf_cell(c, f, NULL, gates, hn, replay);
        memcpy(f->mp, c->m0, Dz * sizeof(double));
        memcpy(f->Pp, c->P0, Dz * Dz * sizeof(double));
    } else {
        memcpy(f->x, m, Dz * sizeof(double));
        memcpy(f->x + Dz, u, Du * sizeof(double));
        gf_cell(c, f, h, gates, hn, replay);
        gf_mm(f->mp, f->A, m, Dz, Dz, 1, 0, 0, 1.0, 0);
        gf_mm(f->mp, f->B, u, Dz, Du, 1, 0, 0, 1.0, 1);
        gf_mm(f->t1, f->A, P, Dz, Dz, Dz, 0, 0, 1.0, 0);
        memcpy(f->Pp, c->Q, Dz * Dz * sizeof(double));
        gf_mm(f->Pp, f->t1, f->A, Dz, Dz, Dz, 0, 1, 1.0, 1);
    }
    f->al = al;
    f->ll = 0.0;
    memcpy(f->mf, f->mp, Dz * sizeof(double));
    memcpy(f->Pf, f->Pp, Dz * Dz * sizeof(double));
    if (!(al > 0.0)) return 0;
    /* G = P C^T, S = alpha C G + R, S = L L^T, Si = S^{-1} */
    gf_mm(f->G, f->Pp, f->C, Dz, Dz, Da, 0, 1, 1.0, 0);
    memcpy(f->S, c->R, Da * Da * sizeof(double));
    gf_mm(f->S, f->C, f->G, Da, Dz, Da, 0, 0, al, 1);
    {
        double *L = f->t1, *Li = f->t2, logdet = 0.0, quad = 0.0;
        memset(L, 0, Da * Da * sizeof(double));
        memset(Li, 0, Da * Da * sizeof(double));
        for (j = 0; j < Da; j++) {
            double d = f->S[j * Da + j];
            for (q = 0; q < j; q++) d -= L[j * Da + q] * L[j * Da + q];
            if (!(d > 0.0) || !isfinite(d)) return 1;
            d = sqrt(d);
            L[j * Da + j] = d;
            logdet += 2.0 * log(d);
            for (i = j + 1; i < Da; i++) {
                double s = f->S[i * Da + j];
                for (q = 0; q < j; q++) s -= L[i * Da + q] * L[j * Da + q];
                L[i * Da + j] = s / d;
            }
        }
        for (j = 0; j < Da; j++) {  /* L^{-1}, column j */
            for (i = j; i < Da; i++) {
                double s = i == j ? 1.0 : 0.0;
                for (q = j; q < i; q++) s -= L[i * Da + q] * Li[q * Da + j];
                Li[i * Da + j] = s / L[i * Da + i];
            }
        }
        gf_mm(f->Si, Li, Li, Da, Da, Da, 1, 0, 1.0, 0);  /* S^{-1} = L^{-T} L^{-1} */
        for (i = 0; i < Da; i++) {
            double s = a[i];
            for (q = 0; q < Dz; q++) s -= f->C[i * Dz + q] * f->mp[q];
            f->res[i] = s;
        }
        for (i = 0; i < Da; i++)
            for (j = 0; j < Da; j++) quad += f->res[i] * f->Si[i * Da + j] * f->res[j];
        f->ll = -0.5 * (Da * KF_LOG_2PI + logdet - Da * log(al) + al * quad);
    }
    gf_mm(f->Kt, f->G, f->Si, Dz, Da, Da, 0, 0, 1.0, 0);
    gf_mm(f->mf, f->Kt, f->res, Dz, Da, 1, 0, 0, al, 1);
    gf_mm(f->Pf, f->Kt, f->G, Dz, Da, Dz, 0, 1, -al, 1);
    return 0;
}

long gru_filter_fwd(long N, long T, long Dz, long Da, long Du, long H, long K,
                    const double *a, const double *u, const double *alpha,
                    const double *Wih, const double *WihT, const double *bih, const double *Whh,
                    const double *WhhT, const double *bhh, const double *Wl, const double *WlT,
                    const double *bl, const double *x0, const double *Ab, const double *Bb,
                    const double *Cb, const double *Q, const double *R, const double *m0,
                    const double *P0, double *ll, double *ms, double *Ps, double *hs,
                    double *gates)
{
    GFNet c = {Dz, Da, Du, H, K, Dz + Du, Wih, WihT, bih, Whh, WhhT, bhh, Wl, WlT, bl, x0,
               Ab, Bb, Cb, Q, R, m0, P0};
    GFFrame f;
    long n, k;
    double *buf = malloc(gf_frame_size(&c) * sizeof(double));
    if (buf == NULL) return -1;
    gf_frame_init(&c, &f, buf);
    for (n = 0; n < N; n++) {
        double total = 0.0;
        for (k = 0; k < T; k++) {
            long prev = n * T + k - 1;
            double al = alpha != NULL ? alpha[n * T + k] : 1.0;
            if (gf_forward_frame(&c, &f, k, ms + prev * Dz, Ps + prev * Dz * Dz, hs + prev * H,
                                 k ? u + (n * (T - 1) + k - 1) * Du : NULL,
                                 a + (n * T + k) * Da, al, gates + (n * T + k) * (4 * H + K),
                                 hs + (n * T + k) * H, 0)) {
                free(buf);
                return 1 + n * T + k;
            }
            total += f.ll;
            memcpy(ms + (n * T + k) * Dz, f.mf, Dz * sizeof(double));
            memcpy(Ps + (n * T + k) * Dz * Dz, f.Pf, Dz * Dz * sizeof(double));
        }
        ll[n] = total;
    }
    free(buf);
    return 0;
}

typedef struct {  /* adjoints of one frame */
    double *dm, *dP, *dh, *dmp, *dPp, *dA, *dB, *dC, *dKt, *dres, *dG, *dSi, *sr, *dS, *t;
    double *dmprev, *dPprev, *dhprev, *dhn, *dgi, *dgh, *dx, *dw;
} GFAdj;

static long gf_adj_size(const GFNet *c) {
    long Dz = c->Dz, Da = c->Da, H = c->H, M = (Dz + Da) * (Dz + Da);
    return 2 * Dz + 2 * Dz * Dz + Dz * Dz + Dz * c->Du + Da * Dz + 2 * Dz * Da + Da + Da * Da
           + Da + Da * Da + M + Dz + Dz * Dz + 3 * H + 6 * H + c->In + c->K + H;
}

static void gf_adj_init(const GFNet *c, GFAdj *d, double *buf) {
    long Dz = c->Dz, Da = c->Da, H = c->H, M = (Dz + Da) * (Dz + Da);
    d->dm = gf_take(&buf, Dz); d->dP = gf_take(&buf, Dz * Dz); d->dh = gf_take(&buf, H);
    d->dmp = gf_take(&buf, Dz); d->dPp = gf_take(&buf, Dz * Dz); d->dA = gf_take(&buf, Dz * Dz);
    d->dB = gf_take(&buf, Dz * c->Du); d->dC = gf_take(&buf, Da * Dz);
    d->dKt = gf_take(&buf, Dz * Da); d->dres = gf_take(&buf, Da); d->dG = gf_take(&buf, Dz * Da);
    d->dSi = gf_take(&buf, Da * Da); d->sr = gf_take(&buf, Da); d->dS = gf_take(&buf, Da * Da);
    d->t = gf_take(&buf, M); d->dmprev = gf_take(&buf, Dz); d->dPprev = gf_take(&buf, Dz * Dz);
    d->dhprev = gf_take(&buf, H); d->dhn = gf_take(&buf, H); d->dgi = gf_take(&buf, 3 * H);
    d->dgh = gf_take(&buf, 3 * H); d->dx = gf_take(&buf, c->In); d->dw = gf_take(&buf, c->K);
}

/* The update's adjoint: (dm, dP, g) of the filtered moments and ll -> dmp, dPp, dC, da, dR. */
static void gf_update_adjoint(const GFNet *c, const GFFrame *f, GFAdj *d, double g, double *da,
                              double *gR) {
    long Dz = c->Dz, Da = c->Da, i, j;
    double al = f->al;
    memcpy(d->dmp, d->dm, Dz * sizeof(double));
    memcpy(d->dPp, d->dP, Dz * Dz * sizeof(double));
    memset(d->dC, 0, Da * Dz * sizeof(double));
    if (!(al > 0.0)) { memset(da, 0, Da * sizeof(double)); return; }
    /* dKt = alpha dm res^T - alpha dP G; dres = alpha Kt^T dm - alpha g Si res */
    gf_mm(d->dKt, d->dm, f->res, Dz, 1, Da, 0, 0, al, 0);
    gf_mm(d->dKt, d->dP, f->G, Dz, Dz, Da, 0, 0, -al, 1);
    gf_mm(d->sr, f->Si, f->res, Da, Da, 1, 0, 0, 1.0, 0);
    gf_mm(d->dres, f->Kt, d->dm, Da, Dz, 1, 1, 0, al, 0);
    for (i = 0; i < Da; i++) d->dres[i] -= al * g * d->sr[i];
    /* dG = -alpha dP^T Kt + dKt Si; dSi = G^T dKt */
    gf_mm(d->dG, d->dP, f->Kt, Dz, Dz, Da, 1, 0, -al, 0);
    gf_mm(d->dG, d->dKt, f->Si, Dz, Da, Da, 0, 0, 1.0, 1);
    gf_mm(d->dSi, f->G, d->dKt, Da, Dz, Da, 1, 0, 1.0, 0);
    /* dS = -g/2 Si + alpha g/2 sr sr^T - Si dSi Si */
    gf_mm(d->t, d->dSi, f->Si, Da, Da, Da, 0, 0, 1.0, 0);
    gf_mm(d->dS, f->Si, d->t, Da, Da, Da, 0, 0, -1.0, 0);
    for (i = 0; i < Da; i++)
        for (j = 0; j < Da; j++)
            d->dS[i * Da + j] += -0.5 * g * f->Si[i * Da + j] + 0.5 * al * g * d->sr[i] * d->sr[j];
    /* G = Pp C^T */
    gf_mm(d->dPp, d->dG, f->C, Dz, Da, Dz, 0, 0, 1.0, 1);
    gf_mm(d->dC, d->dG, f->Pp, Da, Dz, Dz, 1, 0, 1.0, 1);
    /* S = alpha C Pp C^T + R */
    for (i = 0; i < Da * Da; i++) gR[i] += d->dS[i];
    gf_mm(d->t, d->dS, f->C, Da, Da, Dz, 0, 0, 1.0, 0);          /* dS C */
    gf_mm(d->dC, d->t, f->Pp, Da, Dz, Dz, 0, 1, al, 1);          /* dS C Pp^T */
    gf_mm(d->dPp, f->C, d->t, Dz, Da, Dz, 1, 0, al, 1);          /* C^T dS C */
    gf_mm(d->t, d->dS, f->C, Da, Da, Dz, 1, 0, 1.0, 0);          /* dS^T C */
    gf_mm(d->dC, d->t, f->Pp, Da, Dz, Dz, 0, 0, al, 1);          /* dS^T C Pp */
    /* res = a - C mp */
    memcpy(da, d->dres, Da * sizeof(double));
    gf_mm(d->dC, d->dres, f->mp, Da, 1, Dz, 0, 0, -1.0, 1);
    gf_mm(d->dmp, f->C, d->dres, Dz, Da, 1, 1, 0, -1.0, 1);
}

typedef struct {
    double *x0, *Ab, *Bb, *Cb, *Q, *R, *m0, *P0;
} GFGrad;

/* The mixing weights', softmax's and GRU cell's adjoints: dA, dB, dC and dh -> the bases'
 * gradients, the gates' pre-activation adjoints dgi = dL/d(W_ih x + b_ih), dgh (3H each) and
 * the logits' dl (K) of this frame (the weight gradients are their outer products with the
 * inputs, summed by the caller as matrix products), dx (the cell's input) and dhprev. */
static void gf_gru_adjoint(const GFNet *c, const GFFrame *f, GFAdj *d, const double *hprev,
                           GFGrad *gr, double *dgi, double *dgh, double *dl) {
    long H = c->H, K = c->K, G3 = 3 * H, i, j;
    long nA = c->Dz * c->Dz, nB = c->Dz * c->Du, nC = c->Da * c->Dz;
    double s = 0.0;
    for (j = 0; j < K; j++) {
        double v = 0.0, wj = f->w[j];
        for (i = 0; i < nA; i++) { v += c->Ab[j * nA + i] * d->dA[i]; gr->Ab[j * nA + i] += wj * d->dA[i]; }
        for (i = 0; i < nB; i++) { v += c->Bb[j * nB + i] * d->dB[i]; gr->Bb[j * nB + i] += wj * d->dB[i]; }
        for (i = 0; i < nC; i++) { v += c->Cb[j * nC + i] * d->dC[i]; gr->Cb[j * nC + i] += wj * d->dC[i]; }
        d->dw[j] = v;
        s += wj * v;
    }
    memcpy(d->dhn, d->dh, H * sizeof(double));
    for (j = 0; j < K; j++) dl[j] = f->w[j] * (d->dw[j] - s);
    gf_gemv_t(d->dhn, c->Wl, dl, K, H);
    for (j = 0; j < H; j++) {
        double hp = hprev != NULL ? hprev[j] : 0.0, dhn = d->dhn[j], r = f->r[j], z = f->z[j];
        double n = f->n[j], dn = dhn * (1.0 - z), dz = dhn * (hp - n);
        double dpn = dn * (1.0 - n * n), dpz = dz * z * (1.0 - z);
        double dpr = dpn * f->gh[2 * H + j] * r * (1.0 - r);
        d->dhprev[j] = dhn * z;
        dgi[j] = dpr; dgi[H + j] = dpz; dgi[2 * H + j] = dpn;
        dgh[j] = dpr; dgh[H + j] = dpz; dgh[2 * H + j] = dpn * r;
    }
    memset(d->dx, 0, c->In * sizeof(double));
    gf_gemv_t(d->dx, c->Wih, dgi, G3, c->In);
    if (hprev != NULL) gf_gemv_t(d->dhprev, c->Whh, dgh, G3, H);
}

/* The predict step's adjoint (k >= 1): dmp, dPp -> dA, dB, dmprev, dPprev, du, dQ. */
static void gf_predict_adjoint(const GFNet *c, const GFFrame *f, GFAdj *d, const double *m,
                               const double *P, const double *u, double *du, double *gQ) {
    long Dz = c->Dz, Du = c->Du, i;
    gf_mm(d->dA, d->dmp, m, Dz, 1, Dz, 0, 0, 1.0, 0);
    gf_mm(d->t, f->A, P, Dz, Dz, Dz, 0, 1, 1.0, 0);              /* A P^T */
    gf_mm(d->dA, d->dPp, d->t, Dz, Dz, Dz, 0, 0, 1.0, 1);
    gf_mm(d->t, f->A, P, Dz, Dz, Dz, 0, 0, 1.0, 0);              /* A P */
    gf_mm(d->dA, d->dPp, d->t, Dz, Dz, Dz, 1, 0, 1.0, 1);
    gf_mm(d->dmprev, f->A, d->dmp, Dz, Dz, 1, 1, 0, 1.0, 0);
    gf_mm(d->dB, d->dmp, u, Dz, 1, Du, 0, 0, 1.0, 0);
    gf_mm(du, f->B, d->dmp, Du, Dz, 1, 1, 0, 1.0, 0);
    gf_mm(d->t, d->dPp, f->A, Dz, Dz, Dz, 0, 0, 1.0, 0);         /* dPp A */
    gf_mm(d->dPprev, f->A, d->t, Dz, Dz, Dz, 1, 0, 1.0, 0);
    for (i = 0; i < Dz * Dz; i++) gQ[i] += d->dPp[i];
}

long gru_filter_bwd(long N, long T, long Dz, long Da, long Du, long H, long K,
                    const double *a, const double *u, const double *alpha,
                    const double *Wih, const double *WihT, const double *bih, const double *Whh,
                    const double *WhhT, const double *bhh, const double *Wl, const double *WlT,
                    const double *bl, const double *x0, const double *Ab, const double *Bb,
                    const double *Cb, const double *Q, const double *R, const double *m0,
                    const double *P0, const double *ms, const double *Ps, double *hs,
                    double *gates, const double *g, double *da, double *du, double *dgi,
                    double *dgh, double *dl, double *gx0, double *gAb, double *gBb, double *gCb,
                    double *gQ, double *gR, double *gm0, double *gP0)
{
    GFNet c = {Dz, Da, Du, H, K, Dz + Du, Wih, WihT, bih, Whh, WhhT, bhh, Wl, WlT, bl, x0,
               Ab, Bb, Cb, Q, R, m0, P0};
    GFGrad gr = {gx0, gAb, gBb, gCb, gQ, gR, gm0, gP0};
    GFFrame f;
    GFAdj d;
    long n, k, i;
    double *buf = malloc((gf_frame_size(&c) + gf_adj_size(&c)) * sizeof(double));
    if (buf == NULL) return -1;
    gf_frame_init(&c, &f, buf);
    gf_adj_init(&c, &d, buf + gf_frame_size(&c));
    for (n = 0; n < N; n++) {
        memset(d.dm, 0, Dz * sizeof(double));
        memset(d.dP, 0, Dz * Dz * sizeof(double));
        memset(d.dh, 0, H * sizeof(double));
        for (k = T - 1; k >= 0; k--) {
            long prev = n * T + k - 1;
            const double *m = ms + prev * Dz, *P = Ps + prev * Dz * Dz, *h = hs + prev * H;
            const double *uk = k ? u + (n * (T - 1) + k - 1) * Du : NULL;
            double al = alpha != NULL ? alpha[n * T + k] : 1.0;
            if (gf_forward_frame(&c, &f, k, m, P, h, uk, a + (n * T + k) * Da, al,
                                 gates + (n * T + k) * (4 * H + K), hs + (n * T + k) * H, 1)) {
                free(buf);
                return 1 + n * T + k;
            }
            gf_update_adjoint(&c, &f, &d, g[n], da + (n * T + k) * Da, gR);
            if (k) {
                gf_predict_adjoint(&c, &f, &d, m, P, uk, du + (n * (T - 1) + k - 1) * Du, gQ);
            } else {
                memset(d.dA, 0, Dz * Dz * sizeof(double));
                memset(d.dB, 0, Dz * Du * sizeof(double));
                for (i = 0; i < Dz; i++) gm0[i] += d.dmp[i];
                for (i = 0; i < Dz * Dz; i++) gP0[i] += d.dPp[i];
            }
            gf_gru_adjoint(&c, &f, &d, k ? h : NULL, &gr, dgi + (n * T + k) * 3 * H,
                           dgh + (n * T + k) * 3 * H, dl + (n * T + k) * K);
            if (k) {
                double *duk = du + (n * (T - 1) + k - 1) * Du;
                for (i = 0; i < Dz; i++) d.dm[i] = d.dmprev[i] + d.dx[i];
                for (i = 0; i < Du; i++) duk[i] += d.dx[Dz + i];
                memcpy(d.dP, d.dPprev, Dz * Dz * sizeof(double));
                memcpy(d.dh, d.dhprev, H * sizeof(double));
            } else {
                for (i = 0; i < c.In; i++) gx0[i] += d.dx[i];
            }
        }
    }
    free(buf);
    return 0;
}
