// slamd live dashboard. Plain modern JavaScript, no build step, no external resources.
//
// Data flow: a Feed follows one session (SSE on /events, else polling with ETags) and keeps
// its map, pose, trajectory, stats and a NIS series; MapViews draw feeds onto canvases, only
// when something changed, in one requestAnimationFrame per burst of changes.
'use strict';

(() => {
  const CHI2_2_95 = 5.991464547107979; // χ²₂(0.95): semi-axes of a 95 % ellipse are √(k λ)
  const POLL_MS = 500; // polling period when SSE is unavailable
  const DOWN_POLL_MS = 1500; // polling period while the server is unreachable
  const LIST_MS = 2000; // session list refresh
  const SSE_RETRY_MS = 5000; // re-try SSE this long after the browser gave up on it
  const MIN_REFRESH_MS = 100; // at most ~10 map re-reads per second per session
  const MAX_SSE = 3; // HTTP/1.1 allows 6 connections per origin: keep some for fetches
  const TRAJ_PAGE = 10000;
  const NIS_KEEP = 600;
  const FLEET_AUTO_MAX = 12; // sessions shown in the fleet view when none is ticked
  // Maps with more landmarks than this are read by window (`/map?bbox=` around what the views
  // show, padded by WINDOW_PAD of its span each side and snapped to a grid, so that small pans
  // and the robot's progress keep the same window and its ETag), not whole.
  const WINDOW_FROM = 2000;
  const WINDOW_PAD = 0.5;
  const WINDOW_SHRINK = 4;
  const LAYER_CHUNK = 256;
  const ELLIPSE_FILL_PX = 6; // confirmed ellipses smaller than this [px] are not filled // subpaths per canvas path of landmarks (see MapView.drawLandmarks)

  const query = new URLSearchParams(location.search);
  const FORCE_POLL = query.has('poll'); // ?poll: never use SSE (e.g. behind a buffering proxy)

  // A server with a tokens file needs a bearer token. Open the page as /#token=… (a fragment
  // never reaches the server or its logs) or paste it into the form shown on a 401; it is kept
  // for this tab only. Fetches send it as a header; EventSource cannot, so SSE passes it as
  // ?access_token= (the server strips it before logging).
  const TOKEN_KEY = 'slamd-token';
  const auth = { token: sessionStorage.getItem(TOKEN_KEY) || '' };
  /** Takes a `#token=…` off the address bar (and out of history and bookmarks) and keeps it;
   *  the rest of the fragment (`#token=…&session=…`) still says what to show. */
  function takeTokenFromHash() {
    const frag = new URLSearchParams(location.hash.slice(1));
    if (!frag.has('token')) return false;
    auth.token = frag.get('token');
    sessionStorage.setItem(TOKEN_KEY, auth.token);
    frag.delete('token');
    const rest = frag.toString();
    history.replaceState(null, '', location.pathname + location.search + (rest ? `#${rest}` : ''));
    return true;
  }
  takeTokenFromHash();
  const withToken = (url) => (auth.token
    ? `${url}${url.includes('?') ? '&' : '?'}access_token=${encodeURIComponent(auth.token)}`
    : url);

  const css = getComputedStyle(document.documentElement);
  const color = (name, fallback) => (css.getPropertyValue(name) || '').trim() || fallback;
  const C = {
    bg: color('--bg', '#0d1117'),
    grid: '#18202b',
    axis: '#2a3546',
    gridText: '#5b6675',
    confirmed: color('--confirmed', '#4cc9f0'),
    provisional: color('--provisional', '#ffa94d'),
    robot: color('--robot', '#ff5c8a'),
    traj: color('--traj', '#7ee787'),
    ray: color('--ray', '#ffe066'),
    accent: color('--accent', '#58a6ff'),
    muted: color('--muted', '#8b96a5'),
    label: '#9fb0c3',
  };

  /** Distinct colours for the robots of a multi-robot session. */
  const ROBOT_COLOURS = ['#ff5c8a', '#4cc9f0', '#90be6d', '#f9c74f', '#b388ff', '#f3722c', '#43aa8b', '#f8961e'];
  function robotColour(k) {
    return ROBOT_COLOURS[k % ROBOT_COLOURS.length];
  }

  // ---------------------------------------------------------------- test/debug hook
  const debug = (window.slamdDebug = {
    drawnLandmarks: 0, // landmarks (confirmed + provisional) drawn in the last frame of the map
    drawnConfirmed: 0,
    drawnProvisional: 0,
    frames: 0, // frames drawn by the main map
    lastSeq: -1, // seq of the data last drawn (-1: none)
    version: 0,
    mapVersion: 0,
    session: null,
    transport: 'idle',
    trajectoryPoints: 0,
    rays: 0,
    drawMs: 0,
    mapReads: [], // the last 50 map URLs read (a window shows as ?bbox=)
    mapNotModified: 0, // map reads answered 304 (the window's ETag still current)
    staleReads: 0, // map reads dropped as older than the events already applied
    window: null, // the main map's window held, [xmin, ymin, xmax, ymax] (null: whole map)
    heldLandmarks: 0, // landmarks the main map's feed holds (all, or the window's)
    mode: 'single',
    fleet: [],
    sessionsListed: 0,
    serverOk: null,
    authProblem: null, // 'missing' | 'rejected' after a 401
    poseEllipse: null, // {major, minor, angle} of the robot's 95 % ellipse
    robotsDrawn: [], // multi-robot sessions: name, colour and trajectory points per robot drawn
    styles: { confirmed: C.confirmed, provisional: C.provisional, provisionalDash: [4, 3] },
    /** Screen position (CSS px, canvas-relative) of a world point on the main map. */
    project: (x, y) => (mainView ? mainView.toScreen(x, y) : null),
    /** The main map's landmarks held, as {id: observations}. */
    heldObservations: () =>
      mainView && mainView.feed ? Object.fromEntries(mainView.feed.landmarks.map((l) => [l.id, l.observations])) : null,
    /** RGBA of the main map's pixel at a world point. */
    pixelAt: (x, y) => (mainView ? mainView.pixelAt(x, y) : null),
    /** Mean time [ms] of `n` full redraws of the main map, each rasterised (read back). */
    benchmark: (n = 30) => {
      if (!mainView) return null;
      const t0 = performance.now();
      for (let i = 0; i < n; i++) {
        mainView.draw();
        mainView.ctx.getImageData(0, 0, 1, 1);
      }
      return (performance.now() - t0) / n;
    },
    /** `benchmark(n)` with the main map's landmarks replaced, for the measurement only, by
     *  `count` confirmed ones with ellipses spread over the view (a map of any size without a
     *  session of that size): {ms, drawn}. The session's own map is put back after. */
    benchmarkMap: (count, n = 10) => {
      const f = mainView && mainView.feed;
      if (!f) return null;
      const [x0, y0, x1, y1] = mainView.worldRect();
      const side = Math.ceil(Math.sqrt(count));
      const dx = (x1 - x0) / side;
      const dy = (y1 - y0) / side;
      const synthetic = Array.from({ length: count }, (_, k) => ({
        id: `synthetic-${k}`,
        x: x0 + ((k % side) + 0.5) * dx,
        y: y0 + (Math.floor(k / side) + 0.5) * dy,
        status: 'confirmed',
        observations: 1,
        ellipse: { semi_major: 0.4 * Math.min(dx, dy), semi_minor: 0.2 * Math.min(dx, dy), angle: 0.7 * k },
      }));
      const held = { landmarks: f.landmarks, rays: f.rays, auto: mainView.auto };
      Object.assign(f, { landmarks: synthetic, rays: [] });
      mainView.auto = false;
      const ms = debug.benchmark(n);
      const drawn = debug.drawnLandmarks;
      Object.assign(f, { landmarks: held.landmarks, rays: held.rays });
      mainView.auto = held.auto;
      mainView.markDirty();
      return { ms, drawn };
    },
  });

  // Problems a person would see in the console, counted for tests.
  debug.errors = [];
  window.addEventListener('error', (e) => debug.errors.push(String(e.message || e)));
  window.addEventListener('unhandledrejection', (e) => debug.errors.push(`unhandled rejection: ${e.reason}`));
  document.addEventListener('securitypolicyviolation', (e) => debug.errors.push(`CSP: ${e.violatedDirective} ${e.blockedURI}`));

  // ---------------------------------------------------------------- helpers
  const $ = (id) => document.getElementById(id);
  const el = (tag, cls, text) => {
    const e = document.createElement(tag);
    if (cls) e.className = cls;
    if (text != null) e.textContent = text;
    return e;
  };
  const fmt = (v, d = 2) => (v == null || !Number.isFinite(v) ? '–' : v.toFixed(d));
  const shortId = (id) => id.slice(0, 8);
  const sessionName = (s) => s.name || `session ${shortId(s.id)}`;

  /** GET JSON honouring an ETag. Network errors have no `status`; HTTP errors do. */
  async function getJSON(url, etag) {
    const headers = { Accept: 'application/json' };
    if (etag) headers['If-None-Match'] = etag;
    if (auth.token) headers.Authorization = `Bearer ${auth.token}`;
    const res = await fetch(url, { headers, cache: 'no-store' });
    if (res.status === 304) return { status: 304, etag };
    if (res.status === 401) askForToken();
    if (!res.ok) {
      const err = new Error(`${res.status} on ${url}`);
      err.status = res.status;
      throw err;
    }
    return { status: res.status, etag: res.headers.get('ETag'), body: await res.json() };
  }

  /** Shows the token form (the server answered 401); a submitted token is used from then on. */
  function askForToken() {
    const form = document.getElementById('token-form');
    if (!form || !form.hidden) return;
    form.hidden = false;
    form.addEventListener('submit', (e) => {
      e.preventDefault();
      auth.token = document.getElementById('token-input').value.trim();
      sessionStorage.setItem(TOKEN_KEY, auth.token);
      form.hidden = true;
      location.reload();
    }, { once: true });
  }

  /** 95 % ellipse of a 2×2 covariance [[a, b], [b, d]]: semi-axes and major-axis angle. */
  function ellipseOf(a, b, d) {
    const mid = 0.5 * (a + d);
    const rad = Math.sqrt(0.25 * (a - d) * (a - d) + b * b);
    return {
      major: Math.sqrt(CHI2_2_95 * Math.max(mid + rad, 0)),
      minor: Math.sqrt(CHI2_2_95 * Math.max(mid - rad, 0)),
      angle: 0.5 * Math.atan2(2 * b, a - d),
    };
  }

  /** A round grid spacing (1, 2 or 5 × 10^k) near `raw`. */
  function niceStep(raw) {
    const p = Math.pow(10, Math.floor(Math.log10(raw)));
    const m = raw / p;
    return (m < 1.5 ? 1 : m < 3.5 ? 2 : m < 7.5 ? 5 : 10) * p;
  }

  const fmtLen = (m) => (m >= 1000 ? `${+(m / 1000).toPrecision(3)} km` : m >= 1 ? `${+m.toPrecision(3)} m` : `${+(m * 100).toPrecision(3)} cm`);

  // ---------------------------------------------------------------- drawing scheduler
  const views = new Set();
  let framePending = false;
  let uiDirty = true;

  function requestFrame() {
    if (framePending) return;
    framePending = true;
    requestAnimationFrame(frame);
  }

  function frame() {
    framePending = false;
    for (const v of views) if (v.dirty) v.draw();
    if (uiDirty) {
      uiDirty = false;
      updateTexts();
    }
  }

  function markUi() {
    uiDirty = true;
    requestFrame();
  }

  // ---------------------------------------------------------------- one session's data
  class Feed {
    constructor(id) {
      this.id = id;
      this.base = `/v1/sessions/${encodeURIComponent(id)}`;
      this.landmarks = [];
      this.index = new Map(); // landmark id → position in `landmarks`
      this.confirmed = 0;
      this.provisional = 0;
      this.pose = null; // {x, y, theta, covariance|null}
      this.poseEllipse = null;
      this.traj = []; // x0, y0, x1, y1, …
      this.trajLast = null; // index of the last pose held
      this.trajBox = null; // [xmin, ymin, xmax, ymax]
      // Multi-robot sessions: per robot {name, pose, ellipse, traj: [x0, y0, …], last}.
      this.robots = [];
      this.stats = null;
      this.nis = []; // {batch, cum}
      this.nisPrev = null;
      this.rays = []; // landmark ids sighted in the last update
      this.etag = { map: null, pose: null, stats: null, traj: null };
      this.window = null; // [xmin, ymin, xmax, ymax] of the map held, null: the whole map
      this.version = 0;
      this.mapVersion = 0;
      this.lastEventVersion = -1;
      this.lastEventAt = -Infinity; // performance.now() of the last event applied
      this.seq = null;
      this.transport = 'connecting';
      this.gone = false;
      this.views = new Set();
      this.refs = 0;
      this.wantSSE = false;
      this.es = null;
      this.polling = false;
      this.pollTimer = null;
      this.sseRetry = null;
      this.busy = false;
      this.again = false;
      this.lastRefresh = 0;
      this.refreshTimer = null;
      this.stopped = false;
      this.loaded = false;
    }

    start() {
      this.refresh();
      if (!this.wantSSE) this.startPolling();
    }

    stop() {
      this.stopped = true;
      this.closeSSE();
      this.stopPolling();
      clearTimeout(this.refreshTimer);
      clearTimeout(this.sseRetry);
    }

    setWantSSE(want) {
      want = want && !FORCE_POLL;
      if (want === this.wantSSE) return;
      this.wantSSE = want;
      if (want) this.openSSE();
      else {
        this.closeSSE();
        this.startPolling();
      }
    }

    setTransport(t) {
      if (this.transport === t) return;
      this.transport = t;
      this.touch();
    }

    // -- SSE
    openSSE() {
      if (this.stopped || this.gone || this.es || !this.wantSSE) return;
      const es = new EventSource(withToken(`${this.base}/events`));
      this.es = es;
      es.addEventListener('open', () => {
        if (this.es !== es) return;
        this.stopPolling();
        this.setTransport('sse');
        this.scheduleRefresh(0); // catch up on anything missed while connecting
      });
      es.addEventListener('batch', (e) => {
        let d;
        try {
          d = JSON.parse(e.data);
        } catch {
          return;
        }
        this.applyEvent(d);
        this.scheduleRefresh();
      });
      es.addEventListener('gap', () => this.scheduleRefresh(0));
      es.addEventListener('deleted', () => this.markGone());
      es.addEventListener('error', () => {
        if (this.es !== es) return;
        if (es.readyState === EventSource.CLOSED) {
          // The browser gave up (e.g. a 404 after a server restart): poll, retry SSE later.
          this.closeSSE();
          this.startPolling();
          clearTimeout(this.sseRetry);
          this.sseRetry = setTimeout(() => {
            this.sseRetry = null;
            this.openSSE();
          }, SSE_RETRY_MS);
        } else {
          // The browser reconnects by itself (sending Last-Event-ID); poll meanwhile.
          this.startPolling();
        }
      });
    }

    closeSSE() {
      if (this.es) {
        this.es.close();
        this.es = null;
      }
    }

    // -- polling
    startPolling() {
      if (this.polling || this.stopped || this.gone) return;
      this.polling = true;
      if (this.transport !== 'down') this.setTransport('poll');
      const tick = async () => {
        if (!this.polling) return;
        await this.refresh();
        if (this.polling) this.pollTimer = setTimeout(tick, this.transport === 'down' ? DOWN_POLL_MS : POLL_MS);
      };
      this.pollTimer = setTimeout(tick, 0);
    }

    stopPolling() {
      this.polling = false;
      clearTimeout(this.pollTimer);
      this.pollTimer = null;
    }

    // -- reading
    scheduleRefresh(delay) {
      if (this.refreshTimer || this.stopped) return;
      const wait = delay ?? Math.max(0, this.lastRefresh + MIN_REFRESH_MS - performance.now());
      this.refreshTimer = setTimeout(() => {
        this.refreshTimer = null;
        this.refresh();
      }, wait);
    }

    async refresh() {
      if (this.stopped || this.gone) return;
      if (this.busy) {
        this.again = true;
        return;
      }
      this.busy = true;
      this.lastRefresh = performance.now();
      try {
        await this.fetchAll();
      } finally {
        this.busy = false;
      }
      if (this.again) {
        this.again = false;
        this.scheduleRefresh();
      }
    }

    /** Whether the map is big enough to be read by window (known from the stats). */
    windowed() {
      return !!this.stats && this.stats.landmarks + (this.stats.provisional || 0) > WINDOW_FROM;
    }

    /** The window to read: the held one while it covers every view of this feed and is not
     *  more than WINDOW_SHRINK times their span (a zoom in), else a new one around them. */
    wantedWindow() {
      let r = null;
      for (const v of this.views) {
        const b = v.worldRect();
        r = r ? [Math.min(r[0], b[0]), Math.min(r[1], b[1]), Math.max(r[2], b[2]), Math.max(r[3], b[3])] : b;
      }
      if (!r) return null;
      const w = this.window;
      const span = (b) => Math.max(b[2] - b[0], b[3] - b[1], 1);
      if (w && !this.outsideWindow(r) && span(w) <= WINDOW_SHRINK * span(r)) return w;
      const pad = WINDOW_PAD * Math.max(r[2] - r[0], r[3] - r[1], 1);
      const step = niceStep(pad / 4);
      return [
        Math.floor((r[0] - pad) / step) * step,
        Math.floor((r[1] - pad) / step) * step,
        Math.ceil((r[2] + pad) / step) * step,
        Math.ceil((r[3] + pad) / step) * step,
      ];
    }

    /** Whether `rect` (a view's world rectangle) reaches outside the window held. */
    outsideWindow(rect) {
      const w = this.window;
      return !!w && (rect[0] < w[0] || rect[1] < w[1] || rect[2] > w[2] || rect[3] > w[3]);
    }

    /** GET /map: by window for a big map, conditional only when the window is the one held. */
    async fetchMap() {
      if (!this.stats) {
        // Size unknown: the stats first, so that a big map is never read whole.
        const s = await getJSON(`${this.base}/stats`, null);
        this.setStats(s.body);
        this.etag.stats = s.etag;
      }
      const win = this.windowed() ? this.wantedWindow() : null;
      const held = this.window;
      const same = win === held || (!!win && !!held && win.every((v, i) => v === held[i]));
      const url = win ? `${this.base}/map?bbox=${win.join(',')}` : `${this.base}/map`;
      const m = await getJSON(url, same ? this.etag.map : null);
      return { ...m, url, window: win };
    }

    async fetchAll() {
      const sent = performance.now();
      try {
        const [m, p, s] = await Promise.all([
          this.fetchMap(),
          getJSON(`${this.base}/pose`, this.etag.pose),
          getJSON(`${this.base}/stats`, this.etag.stats),
        ]);
        if (this.stopped) return;
        let changed = false;
        if (m.status === 304) debug.mapNotModified++;
        debug.mapReads.push(m.url);
        if (debug.mapReads.length > 50) debug.mapReads.shift();
        if (m.status !== 304 && this.setMap(m.body, sent)) {
          this.window = m.window;
          this.etag.map = m.etag;
          changed = true;
        }
        if (p.status !== 304 && this.setPose(p.body, sent)) {
          this.etag.pose = p.etag;
          changed = true;
        }
        if (s.status !== 304) {
          this.setStats(s.body);
          this.etag.stats = s.etag;
          changed = true;
        }
        if (await this.fetchTrajectory()) changed = true;
        this.loaded = true;
        if (this.transport === 'down') this.setTransport(this.es && this.es.readyState === EventSource.OPEN ? 'sse' : 'poll');
        if (changed) this.touch();
        serverSeen(true);
      } catch (e) {
        if (this.stopped) return;
        if (e.status === 404) this.markGone();
        else if (e.status === undefined) {
          this.setTransport('down');
          serverSeen(false);
        }
      }
    }

    async fetchTrajectory() {
      if (this.robots.length) return this.fetchRobotTrajectories();
      let changed = false;
      for (let page = 0; page < 20; page++) {
        const since = this.trajLast == null ? '' : `&since=${this.trajLast}`;
        // Only the first page may be conditional: the tag is the session version, which
        // does not change between the pages of one read.
        const r = await getJSON(`${this.base}/trajectory?limit=${TRAJ_PAGE}${since}`, page === 0 ? this.etag.traj : null);
        if (r.status === 304) return changed;
        const poses = r.body.poses;
        let box = this.trajBox;
        for (const pt of poses) {
          if (this.trajLast != null && pt.index <= this.trajLast) continue;
          this.traj.push(pt.x, pt.y);
          this.trajLast = pt.index;
          if (!box) box = [pt.x, pt.y, pt.x, pt.y];
          else {
            if (pt.x < box[0]) box[0] = pt.x;
            if (pt.y < box[1]) box[1] = pt.y;
            if (pt.x > box[2]) box[2] = pt.x;
            if (pt.y > box[3]) box[3] = pt.y;
          }
          changed = true;
        }
        this.trajBox = box;
        if (poses.length < TRAJ_PAGE) {
          this.etag.traj = r.etag;
          break;
        }
        this.etag.traj = null;
      }
      return changed;
    }

    // Each robot's own trajectory (the session's interleaves them all).
    async fetchRobotTrajectories() {
      let changed = false;
      for (const r of this.robots) {
        for (let page = 0; page < 20; page++) {
          const since = r.last == null ? '' : `&since=${r.last}`;
          const url = `${this.base}/robots/${encodeURIComponent(r.name)}/trajectory?limit=${TRAJ_PAGE}${since}`;
          const res = await getJSON(url, null);
          const poses = res.body.poses;
          let box = this.trajBox;
          for (const pt of poses) {
            if (r.last != null && pt.index <= r.last) continue;
            r.traj.push(pt.x, pt.y);
            r.last = pt.index;
            if (!box) box = [pt.x, pt.y, pt.x, pt.y];
            else {
              if (pt.x < box[0]) box[0] = pt.x;
              if (pt.y < box[1]) box[1] = pt.y;
              if (pt.x > box[2]) box[2] = pt.x;
              if (pt.y > box[3]) box[3] = pt.y;
            }
            changed = true;
          }
          this.trajBox = box;
          if (poses.length < TRAJ_PAGE) break;
        }
      }
      return changed;
    }

    setRobots(list) {
      const old = new Map(this.robots.map((r) => [r.name, r]));
      this.robots = (list || []).map((r) => {
        const prev = old.get(r.robot);
        const e = r.ellipse;
        return {
          name: r.robot,
          pose: { x: r.x, y: r.y, theta: r.theta, covariance: r.covariance },
          ellipse: e ? { major: e.semi_major, minor: e.semi_minor, angle: e.angle } : null,
          traj: prev ? prev.traj : [],
          last: prev ? prev.last : null,
        };
      });
    }

    // -- applying data
    resetHistory() {
      this.traj = [];
      this.trajLast = null;
      this.trajBox = null;
      for (const r of this.robots) {
        r.traj = [];
        r.last = null;
      }
      this.nis = [];
      this.nisPrev = null;
      this.etag = { map: null, pose: null, stats: null, traj: null };
      this.window = null; // [xmin, ymin, xmax, ymax] of the map held, null: the whole map
      this.version = 0;
      this.lastEventVersion = -1;
      this.lastEventAt = -Infinity; // performance.now() of the last event applied
    }

    noteVersion(version, seq) {
      if (version >= this.version) {
        this.version = version;
        this.seq = seq;
      }
    }

    /** Whether a read sent at `sent` (performance.now()) answered `version`, older than an
     *  event that arrived while it was in flight. Its answer would put older data (and no
     *  rays) over the event's; that event scheduled another read, which brings its version.
     *  A read sent after the event that still answers older is a server gone back (a restart
     *  that lost what was not yet durable): that one is taken. */
    staleRead(version, sent) {
      return version < this.lastEventVersion && sent < this.lastEventAt;
    }

    /** Takes a map read sent at `sent`; false if it was stale ([`staleRead`]). */
    setMap(m, sent) {
      if (m.version < this.mapVersion) this.resetHistory(); // a different server behind the same id
      else if (this.staleRead(m.version, sent)) {
        debug.staleReads++;
        return false;
      }
      const before = new Map();
      for (const l of this.landmarks) before.set(l.id, l.observations);
      this.landmarks = m.landmarks;
      this.setRobots(m.robots);
      this.reindex();
      if (m.version !== this.mapVersion && m.version !== this.lastEventVersion) {
        // No event described this update (polling): rays to what was sighted since the last read.
        const seen = [];
        for (const l of m.landmarks) {
          const o = before.get(l.id);
          if (o === undefined ? this.mapVersion > 0 : l.observations > o) seen.push(l.id);
        }
        this.rays = seen;
      }
      this.mapVersion = m.version;
      this.noteVersion(m.version, m.seq);
      return true;
    }

    /** Takes a pose read sent at `sent`; false if it was stale ([`staleRead`]). */
    setPose(p, sent) {
      if (this.staleRead(p.version, sent)) return false;
      const c = p.covariance;
      this.pose = { x: p.x, y: p.y, theta: p.theta, covariance: c };
      this.poseEllipse = c ? ellipseOf(c[0][0], 0.5 * (c[0][1] + c[1][0]), c[1][1]) : null;
      this.noteVersion(p.version, p.seq);
    }

    setStats(s) {
      this.stats = s;
      if (s.nis_mean == null || !(s.nis_count > 0)) return;
      const prev = this.nisPrev;
      if (prev && s.nis_count < prev.count) this.nis = [];
      if (prev && s.nis_count > prev.count) {
        const batch = (s.nis_mean * s.nis_count - prev.mean * prev.count) / (s.nis_count - prev.count);
        this.nis.push({ batch, cum: s.nis_mean });
      } else if (!prev || s.nis_count < prev.count) {
        this.nis.push({ batch: null, cum: s.nis_mean });
      }
      if (this.nis.length > NIS_KEEP) this.nis.splice(0, this.nis.length - NIS_KEEP);
      this.nisPrev = { count: s.nis_count, mean: s.nis_mean };
    }

    applyEvent(d) {
      if (d.version <= this.version) return; // replayed or already read
      this.lastEventVersion = d.version;
      this.lastEventAt = performance.now();
      this.noteVersion(d.version, d.seq);
      const cov = this.pose ? this.pose.covariance : null;
      this.pose = { x: d.pose.x, y: d.pose.y, theta: d.pose.theta, covariance: cov };
      for (const l of d.changed) {
        const i = this.index.get(l.id);
        if (i === undefined) {
          this.index.set(l.id, this.landmarks.length);
          this.landmarks.push(l);
        } else this.landmarks[i] = l;
      }
      if (d.removed && d.removed.length) {
        const gone = new Set(d.removed);
        this.landmarks = this.landmarks.filter((l) => !gone.has(l.id));
      }
      this.reindex();
      this.rays = d.changed.map((l) => l.id);
      this.touch();
    }

    reindex() {
      this.index.clear();
      let conf = 0;
      this.landmarks.forEach((l, i) => {
        this.index.set(l.id, i);
        if (l.status === 'confirmed') conf++;
      });
      this.confirmed = conf;
      this.provisional = this.landmarks.length - conf;
    }

    markGone() {
      if (this.gone) return;
      this.gone = true;
      this.closeSSE();
      this.stopPolling();
      this.transport = 'gone';
      this.touch();
      refreshSessionsSoon();
    }

    touch() {
      for (const v of this.views) v.markDirty();
      markUi();
    }

    /** Bounds of everything worth showing: [xmin, ymin, xmax, ymax] or null. A windowed
     *  map's landmarks are left out: they reach as far as the window does, and a fit to
     *  them would widen the window, and so on until it held the whole map. */
    bounds() {
      let b = this.trajBox ? this.trajBox.slice() : null;
      const add = (x, y) => {
        if (!Number.isFinite(x) || !Number.isFinite(y)) return;
        if (!b) b = [x, y, x, y];
        else {
          if (x < b[0]) b[0] = x;
          if (y < b[1]) b[1] = y;
          if (x > b[2]) b[2] = x;
          if (y > b[3]) b[3] = y;
        }
      };
      if (!this.windowed()) for (const l of this.landmarks) add(l.x, l.y);
      if (this.pose) add(this.pose.x, this.pose.y);
      for (const r of this.robots) add(r.pose.x, r.pose.y);
      return b;
    }
  }

  const feeds = new Map();

  function acquireFeed(id) {
    let f = feeds.get(id);
    if (!f) {
      f = new Feed(id);
      feeds.set(id, f);
      f.refs = 1;
      rebalance();
      f.start();
    } else f.refs++;
    return f;
  }

  function releaseFeed(f) {
    if (!f) return;
    if (--f.refs <= 0) {
      f.stop();
      feeds.delete(f.id);
      rebalance();
    }
  }

  /** SSE for the most important feeds (the open map, then fleet tiles in order), polling for the rest. */
  function rebalance() {
    const order = [];
    if (app.mode === 'single' && mainView && mainView.feed) order.push(mainView.feed.id);
    for (const id of app.tileOrder) order.push(id);
    const want = new Set(order.filter((id, i) => order.indexOf(id) === i).slice(0, MAX_SSE));
    for (const f of feeds.values()) f.setWantSSE(want.has(f.id));
  }

  // ---------------------------------------------------------------- a map on a canvas
  class MapView {
    constructor(canvas, { main = false } = {}) {
      this.canvas = canvas;
      this.ctx = canvas.getContext('2d');
      this.main = main;
      this.feed = null;
      this.scale = 20; // px per metre
      this.cx = 0; // world point at the canvas centre
      this.cy = 0;
      this.auto = true; // keep fitting until the user pans or zooms
      this.dirty = true;
      this.frames = 0;
      this.w = 1;
      this.h = 1;
      this.dpr = 1;
      this.stats = { drawn: 0, conf: 0, prov: 0 };
      this.ro = new ResizeObserver(() => this.resize());
      this.ro.observe(canvas);
      this.installInput();
      views.add(this);
      this.resize();
    }

    destroy() {
      this.setFeed(null);
      this.ro.disconnect();
      views.delete(this);
    }

    setFeed(f) {
      if (this.feed === f) return;
      if (this.feed) this.feed.views.delete(this);
      this.feed = f;
      if (f) f.views.add(this);
      this.auto = true;
      this.markDirty();
    }

    markDirty() {
      this.dirty = true;
      requestFrame();
    }

    setAuto(on) {
      this.auto = on;
      if (this.main) $('fit').classList.toggle('active', on);
      this.markDirty();
    }

    resize() {
      const r = this.canvas.getBoundingClientRect();
      this.dpr = window.devicePixelRatio || 1;
      this.w = Math.max(1, r.width);
      this.h = Math.max(1, r.height);
      this.canvas.width = Math.max(1, Math.round(this.w * this.dpr));
      this.canvas.height = Math.max(1, Math.round(this.h * this.dpr));
      this.markDirty();
    }

    toScreen(x, y) {
      return [this.w / 2 + (x - this.cx) * this.scale, this.h / 2 - (y - this.cy) * this.scale];
    }

    /** The world rectangle shown, [xmin, ymin, xmax, ymax] (fitted first when auto). */
    worldRect() {
      if (this.auto) this.fit();
      const [x0, y1] = this.toWorld(0, 0);
      const [x1, y0] = this.toWorld(this.w, this.h);
      return [x0, y0, x1, y1];
    }

    toWorld(sx, sy) {
      return [this.cx + (sx - this.w / 2) / this.scale, this.cy - (sy - this.h / 2) / this.scale];
    }

    pixelAt(x, y) {
      if (this.dirty) this.draw();
      const [sx, sy] = this.toScreen(x, y);
      const px = Math.round(sx * this.dpr);
      const py = Math.round(sy * this.dpr);
      if (px < 0 || py < 0 || px >= this.canvas.width || py >= this.canvas.height) return null;
      return Array.from(this.ctx.getImageData(px, py, 1, 1).data);
    }

    installInput() {
      const c = this.canvas;
      let drag = null;
      c.addEventListener('pointerdown', (e) => {
        if (e.button !== 0) return;
        drag = { x: e.clientX, y: e.clientY, id: e.pointerId };
        c.setPointerCapture(e.pointerId);
        c.classList.add('dragging');
      });
      c.addEventListener('pointermove', (e) => {
        if (!drag || drag.id !== e.pointerId) return;
        const dx = e.clientX - drag.x;
        const dy = e.clientY - drag.y;
        if (dx === 0 && dy === 0) return;
        drag.x = e.clientX;
        drag.y = e.clientY;
        this.cx -= dx / this.scale;
        this.cy += dy / this.scale;
        this.setAuto(false);
      });
      const end = (e) => {
        if (drag && drag.id === e.pointerId) {
          drag = null;
          c.classList.remove('dragging');
        }
      };
      c.addEventListener('pointerup', end);
      c.addEventListener('pointercancel', end);
      c.addEventListener(
        'wheel',
        (e) => {
          e.preventDefault();
          const r = c.getBoundingClientRect();
          const sx = e.clientX - r.left;
          const sy = e.clientY - r.top;
          const [wx, wy] = this.toWorld(sx, sy);
          const unit = e.deltaMode === 1 ? 16 : e.deltaMode === 2 ? 400 : 1;
          const factor = Math.exp(-e.deltaY * unit * 0.0015);
          this.scale = Math.min(1e5, Math.max(1e-3, this.scale * factor));
          // Keep the point under the cursor where it is.
          this.cx = wx - (sx - this.w / 2) / this.scale;
          this.cy = wy + (sy - this.h / 2) / this.scale;
          this.setAuto(false);
        },
        { passive: false },
      );
      c.addEventListener('dblclick', () => this.setAuto(true));
    }

    fit() {
      const b = this.feed && this.feed.bounds();
      if (!b) return;
      const span = Math.max(b[2] - b[0], b[3] - b[1], 2);
      const dx = Math.max(b[2] - b[0], span * 0.05);
      const dy = Math.max(b[3] - b[1], span * 0.05);
      const pad = this.main ? 1.18 : 1.12;
      this.scale = Math.max(1e-3, Math.min(this.w / (dx * pad), this.h / (dy * pad), 400));
      this.cx = 0.5 * (b[0] + b[2]);
      this.cy = 0.5 * (b[1] + b[3]);
    }

    draw() {
      this.dirty = false;
      const t0 = performance.now();
      const ctx = this.ctx;
      const { w, h } = this;
      ctx.setTransform(this.dpr, 0, 0, this.dpr, 0, 0);
      ctx.fillStyle = C.bg;
      ctx.fillRect(0, 0, w, h);
      const f = this.feed;
      let drawn = 0;
      let conf = 0;
      let prov = 0;
      let rays = 0;
      if (f) {
        if (this.auto) this.fit();
        // A big map is held by window: a pan or zoom past it reads the next one.
        if (f.windowed() && f.outsideWindow(this.worldRect())) f.scheduleRefresh(0);
        this.drawGrid(ctx);
        const s = this.scale;
        const ox = w / 2 - this.cx * s;
        const oy = h / 2 + this.cy * s;
        const lms = f.landmarks;

        // Trajectory: one polyline, points closer than a pixel merged.
        const tr = f.traj;
        if (tr.length >= 4) {
          ctx.beginPath();
          let px = ox + tr[0] * s;
          let py = oy - tr[1] * s;
          ctx.moveTo(px, py);
          const last = tr.length - 2;
          for (let i = 2; i <= last; i += 2) {
            const sx = ox + tr[i] * s;
            const sy = oy - tr[i + 1] * s;
            if (i < last && Math.abs(sx - px) + Math.abs(sy - py) < 0.8) continue;
            ctx.lineTo(sx, sy);
            px = sx;
            py = sy;
          }
          ctx.strokeStyle = C.traj;
          ctx.globalAlpha = 0.8;
          ctx.lineWidth = this.main ? 1.6 : 1.2;
          ctx.lineJoin = 'round';
          ctx.stroke();
          ctx.globalAlpha = 1;
        }

        // Multi-robot sessions: each robot's trajectory in its colour.
        f.robots.forEach((r, k) => {
          const t = r.traj;
          if (t.length < 4) return;
          ctx.beginPath();
          ctx.moveTo(ox + t[0] * s, oy - t[1] * s);
          for (let i = 2; i < t.length; i += 2) ctx.lineTo(ox + t[i] * s, oy - t[i + 1] * s);
          ctx.strokeStyle = robotColour(k);
          ctx.globalAlpha = 0.8;
          ctx.lineWidth = this.main ? 1.4 : 1;
          ctx.stroke();
          ctx.globalAlpha = 1;
        });

        // Sightings of the last update: rays from the robot.
        const pose = f.robots.length ? null : f.pose;
        if (pose && f.rays.length) {
          const rx = ox + pose.x * s;
          const ry = oy - pose.y * s;
          ctx.beginPath();
          for (const id of f.rays) {
            const i = f.index.get(id);
            if (i === undefined) continue;
            const l = lms[i];
            ctx.moveTo(rx, ry);
            ctx.lineTo(ox + l.x * s, oy - l.y * s);
            rays++;
          }
          ctx.strokeStyle = C.ray;
          ctx.globalAlpha = 0.55;
          ctx.lineWidth = 1;
          ctx.stroke();
          ctx.globalAlpha = 1;
        }

        ({ drawn, conf, prov } = this.drawLandmarks(ctx, lms, ox, oy, s));

        if (this.main && s > 28 && drawn > 0 && drawn <= 400) this.drawLabels(ctx, ox, oy, s);

        if (pose) this.drawRobot(ctx, f.pose, f.poseEllipse, C.robot, ox + pose.x * s, oy - pose.y * s, s);
        f.robots.forEach((r, k) => {
          this.drawRobot(ctx, r.pose, r.ellipse, robotColour(k), ox + r.pose.x * s, oy - r.pose.y * s, s);
          if (this.main) {
            ctx.fillStyle = robotColour(k);
            ctx.font = '12px sans-serif';
            ctx.fillText(r.name, ox + r.pose.x * s + 10, oy - r.pose.y * s + 14);
          }
        });
        if (this.main) {
          debug.robotsDrawn = f.robots.map((r, k) => ({
            name: r.name,
            colour: robotColour(k),
            points: r.traj.length / 2,
            screen: this.toScreen(r.pose.x, r.pose.y),
          }));
        }
      }
      this.frames++;
      this.stats = { drawn, conf, prov };
      const ms = performance.now() - t0;
      if (this.main) {
        debug.frames = this.frames;
        debug.drawnLandmarks = drawn;
        debug.window = f ? f.window : null;
        debug.heldLandmarks = f ? f.landmarks.length : 0;
        debug.drawnConfirmed = conf;
        debug.drawnProvisional = prov;
        debug.lastSeq = f && f.seq != null ? f.seq : -1;
        debug.version = f ? f.version : 0;
        debug.mapVersion = f ? f.mapVersion : 0; // of the last map read applied
        debug.session = f ? f.id : null;
        debug.transport = f ? f.transport : 'idle';
        debug.trajectoryPoints = f ? f.traj.length / 2 : 0;
        debug.rays = rays;
        debug.poseEllipse = f && f.poseEllipse ? { ...f.poseEllipse } : null;
        debug.drawMs = ms;
        debug.scale = this.scale; // px per metre
        debug.auto = this.auto; // auto-fit on (no pan or zoom since)
        this.updateScaleBar();
      } else if (f) {
        const entry = debug.fleet.find((x) => x.id === f.id);
        if (entry) Object.assign(entry, { drawnLandmarks: drawn, drawnProvisional: prov, frames: this.frames, lastSeq: f.seq ?? -1 });
      }
    }

    /** Landmarks in four batched paths (ellipses and markers, confirmed and provisional),
     *  painted every LAYER_CHUNK landmarks: one path of thousands of ellipses rasterises in
     *  time that grows faster than its size (3,000 took 9 times 1,000 in Chromium), chunks
     *  of a few hundred keep it linear. Off-screen landmarks are culled. */
    drawLandmarks(ctx, lms, ox, oy, s) {
      const { w, h } = this;
      const rDot = this.main ? 2.6 : 2;
      const rRing = this.main ? 5 : 4;
      let drawn = 0;
      let conf = 0;
      let prov = 0;
      let confEll, confRing, confDot, provEll, provDot, pending;
      const begin = () => {
        confEll = new Path2D();
        confRing = new Path2D();
        confDot = new Path2D();
        provEll = new Path2D();
        provDot = new Path2D();
        pending = 0;
      };
      const paint = () => {
        ctx.lineWidth = 1;
        ctx.fillStyle = C.confirmed;
        ctx.globalAlpha = 0.07;
        ctx.fill(confEll);
        ctx.globalAlpha = 0.6;
        ctx.strokeStyle = C.confirmed;
        ctx.stroke(confEll);
        ctx.stroke(confRing);
        ctx.globalAlpha = 1;
        ctx.fill(confDot);

        ctx.setLineDash(debug.styles.provisionalDash);
        ctx.strokeStyle = C.provisional;
        ctx.lineWidth = 1.3;
        ctx.stroke(provEll);
        ctx.setLineDash([]);
        ctx.fillStyle = C.provisional;
        ctx.fill(provDot);
      };
      begin();
      for (let i = 0; i < lms.length; i++) {
        const l = lms[i];
        const sx = ox + l.x * s;
        const sy = oy - l.y * s;
        const isProv = l.status !== 'confirmed';
        const e = l.ellipse;
        const a = e ? e.semi_major * s : 0;
        if (a >= 1.5 && sx > -a && sx < w + a && sy > -a && sy < h + a) {
          const b = Math.max(e.semi_minor * s, 0.75);
          const rot = -e.angle;
          // A confirmed ellipse of a few pixels is outlined only: its 7 % fill would not show.
          const path = isProv ? provEll : a < ELLIPSE_FILL_PX ? confRing : confEll;
          path.moveTo(sx + a * Math.cos(rot), sy + a * Math.sin(rot));
          path.ellipse(sx, sy, a, b, rot, 0, 2 * Math.PI);
          pending++;
        }
        if (sx >= -rRing && sx <= w + rRing && sy >= -rRing && sy <= h + rRing) {
          drawn++;
          pending++;
          if (isProv) {
            prov++;
            provEll.moveTo(sx + rRing, sy);
            provEll.arc(sx, sy, rRing, 0, 2 * Math.PI);
            provDot.rect(sx - 1.5, sy - 1.5, 3, 3);
          } else {
            conf++;
            confDot.moveTo(sx + rDot, sy);
            confDot.arc(sx, sy, rDot, 0, 2 * Math.PI);
          }
        }
        if (pending >= LAYER_CHUNK) {
          paint();
          begin();
        }
      }
      if (pending > 0) paint();
      return { drawn, conf, prov };
    }

    drawGrid(ctx) {
      const { w, h } = this;
      const s = this.scale;
      const step = niceStep((this.main ? 90 : 70) / s);
      const [x0, y1] = this.toWorld(0, 0);
      const [x1, y0] = this.toWorld(w, h);
      ctx.beginPath();
      const ax = new Path2D();
      for (let gx = Math.ceil(x0 / step) * step; gx <= x1; gx += step) {
        const sx = Math.round(this.toScreen(gx, 0)[0]) + 0.5;
        (Math.abs(gx) < step * 1e-6 ? ax : ctx).moveTo(sx, 0);
        (Math.abs(gx) < step * 1e-6 ? ax : ctx).lineTo(sx, h);
      }
      for (let gy = Math.ceil(y0 / step) * step; gy <= y1; gy += step) {
        const sy = Math.round(this.toScreen(0, gy)[1]) + 0.5;
        (Math.abs(gy) < step * 1e-6 ? ax : ctx).moveTo(0, sy);
        (Math.abs(gy) < step * 1e-6 ? ax : ctx).lineTo(w, sy);
      }
      ctx.strokeStyle = C.grid;
      ctx.lineWidth = 1;
      ctx.stroke();
      ctx.strokeStyle = C.axis;
      ctx.stroke(ax);
      if (!this.main) return;
      ctx.fillStyle = C.gridText;
      ctx.font = '10px ui-monospace, "DejaVu Sans Mono", monospace';
      ctx.textBaseline = 'top';
      const dec = Math.max(0, -Math.floor(Math.log10(step)));
      for (let gx = Math.ceil(x0 / step) * step; gx <= x1; gx += step) {
        ctx.fillText(gx.toFixed(dec), this.toScreen(gx, 0)[0] + 3, 3);
      }
      ctx.textBaseline = 'bottom';
      for (let gy = Math.ceil(y0 / step) * step; gy <= y1; gy += step) {
        ctx.fillText(gy.toFixed(dec), 3, this.toScreen(0, gy)[1] - 2);
      }
    }

    drawLabels(ctx, ox, oy, s) {
      ctx.fillStyle = C.label;
      ctx.globalAlpha = 0.75;
      ctx.font = '10px system-ui, "DejaVu Sans", sans-serif';
      ctx.textBaseline = 'middle';
      for (const l of this.feed.landmarks) {
        const sx = ox + l.x * s;
        const sy = oy - l.y * s;
        if (sx < 0 || sx > this.w || sy < 0 || sy > this.h) continue;
        ctx.fillText(l.id, sx + 7, sy - 7);
      }
      ctx.globalAlpha = 1;
    }

    drawRobot(ctx, robotPose, e, colour, rx, ry, s) {
      if (e) {
        const a = Math.max(e.major * s, 0.5);
        const b = Math.max(e.minor * s, 0.5);
        ctx.beginPath();
        ctx.ellipse(rx, ry, a, b, -e.angle, 0, 2 * Math.PI);
        ctx.fillStyle = colour;
        ctx.globalAlpha = 0.14;
        ctx.fill();
        ctx.globalAlpha = 0.9;
        ctx.strokeStyle = colour;
        ctx.lineWidth = 1.3;
        ctx.stroke();
        ctx.globalAlpha = 1;
      }
      const th = -robotPose.theta; // screen y points down
      const L = this.main ? 12 : 9;
      const c = Math.cos(th);
      const sn = Math.sin(th);
      const pt = (fx, fy) => [rx + fx * c - fy * sn, ry + fx * sn + fy * c];
      ctx.beginPath();
      ctx.moveTo(...pt(L, 0));
      ctx.lineTo(...pt(-0.6 * L, 0.55 * L));
      ctx.lineTo(...pt(-0.3 * L, 0));
      ctx.lineTo(...pt(-0.6 * L, -0.55 * L));
      ctx.closePath();
      ctx.fillStyle = colour;
      ctx.fill();
      ctx.strokeStyle = '#ffffff';
      ctx.globalAlpha = 0.85;
      ctx.lineWidth = 1;
      ctx.stroke();
      ctx.beginPath();
      ctx.moveTo(...pt(L, 0));
      ctx.lineTo(...pt(2.2 * L, 0));
      ctx.strokeStyle = colour;
      ctx.lineWidth = 1.5;
      ctx.stroke();
      ctx.globalAlpha = 1;
    }

    updateScaleBar() {
      const box = $('scale');
      if (!this.feed) {
        box.textContent = '';
        return;
      }
      const m = niceStep(100 / this.scale);
      const px = m * this.scale;
      box.innerHTML = '';
      const bar = el('i');
      bar.style.width = `${px.toFixed(0)}px`;
      box.append(bar, document.createTextNode(fmtLen(m)));
    }
  }

  // ---------------------------------------------------------------- NIS over time
  function drawNis(canvas, feed) {
    const dpr = window.devicePixelRatio || 1;
    const r = canvas.getBoundingClientRect();
    const w = Math.max(1, r.width);
    const h = Math.max(1, r.height);
    if (canvas.width !== Math.round(w * dpr) || canvas.height !== Math.round(h * dpr)) {
      canvas.width = Math.round(w * dpr);
      canvas.height = Math.round(h * dpr);
    }
    const ctx = canvas.getContext('2d');
    ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
    ctx.fillStyle = C.bg;
    ctx.fillRect(0, 0, w, h);
    ctx.font = '10px ui-monospace, "DejaVu Sans Mono", monospace';
    const data = feed ? feed.nis : [];
    if (!data.length) {
      ctx.fillStyle = C.muted;
      ctx.textBaseline = 'middle';
      ctx.fillText('no sightings yet', 10, h / 2);
      return;
    }
    let ymax = 6;
    for (const d of data) ymax = Math.max(ymax, Math.min(20, Math.max(d.batch ?? 0, d.cum) * 1.1));
    const L = 24;
    const R = 6;
    const T = 6;
    const B = 14;
    const n = Math.max(data.length - 1, 1);
    const X = (i) => L + ((w - L - R) * i) / n;
    const Y = (v) => T + (h - T - B) * (1 - Math.min(v, ymax) / ymax);
    ctx.strokeStyle = C.grid;
    ctx.lineWidth = 1;
    ctx.fillStyle = C.gridText;
    ctx.textBaseline = 'middle';
    const step = ymax > 12 ? 5 : 2;
    ctx.beginPath();
    for (let v = 0; v <= ymax; v += step) {
      const y = Math.round(Y(v)) + 0.5;
      ctx.moveTo(L, y);
      ctx.lineTo(w - R, y);
      ctx.fillText(String(v), 4, y);
    }
    ctx.stroke();
    ctx.setLineDash([3, 3]);
    ctx.strokeStyle = C.muted;
    ctx.beginPath();
    ctx.moveTo(L, Y(2));
    ctx.lineTo(w - R, Y(2));
    ctx.stroke();
    ctx.setLineDash([]);
    const line = (get, colour, width) => {
      ctx.beginPath();
      let started = false;
      data.forEach((d, i) => {
        const v = get(d);
        if (v == null || !Number.isFinite(v)) return;
        if (started) ctx.lineTo(X(i), Y(v));
        else {
          ctx.moveTo(X(i), Y(v));
          started = true;
        }
      });
      ctx.strokeStyle = colour;
      ctx.lineWidth = width;
      ctx.stroke();
    };
    line((d) => d.batch, C.accent, 1);
    line((d) => d.cum, C.traj, 1.6);
    const last = data[data.length - 1];
    const lx = X(data.length - 1);
    ctx.fillStyle = C.traj;
    ctx.beginPath();
    ctx.arc(lx, Y(last.cum), 2.5, 0, 2 * Math.PI);
    ctx.fill();
    if (last.batch != null && Number.isFinite(last.batch)) {
      ctx.fillStyle = C.accent;
      ctx.beginPath();
      ctx.arc(lx, Y(last.batch), 2, 0, 2 * Math.PI);
      ctx.fill();
    }
    ctx.fillStyle = C.gridText;
    ctx.textBaseline = 'bottom';
    ctx.fillText(data.length === 1 ? 'since the page opened' : `last ${data.length} updates`, L, h - 1);
    ctx.textAlign = 'right';
    ctx.fillText(`mean ${fmt(last.cum)}`, w - R, h - 1);
    ctx.textAlign = 'left';
  }

  // ---------------------------------------------------------------- page state
  const app = {
    mode: 'single',
    selected: null,
    fleet: new Set(), // ticked sessions
    sessions: [], // last list from the server
    tiles: new Map(), // id → {root, view, feed, counts, transport}
    tileOrder: [],
    serverOk: null,
    authProblem: null, // 'missing' | 'rejected': the server answered 401 without / to our token
  };
  let mainView = null;

  /** `#session=<id>&name=<name>&fleet=<id>,<id>&mode=fleet`: what is shown, so a link or a
   *  reload keeps it. The name lets a bookmarked link follow a session that was replaced by a
   *  newer one of the same name (the demo's robots start a fresh session every run). */
  function readHash() {
    const h = new URLSearchParams(location.hash.slice(1));
    app.selected = h.get('session') || app.selected;
    if (app.selected && h.get('name')) knownNames.set(app.selected, h.get('name'));
    app.fleet = new Set((h.get('fleet') || '').split(',').filter(Boolean));
    return h.get('mode') === 'fleet' ? 'fleet' : 'single';
  }

  function applyHash() {
    const mode = readHash();
    renderSessions();
    if (mode === 'fleet') {
      setMode('fleet');
      renderFleet();
    } else if (app.selected) select(app.selected);
    else setMode('single');
  }

  function writeHash() {
    const h = new URLSearchParams();
    if (app.selected) h.set('session', app.selected);
    if (app.selected && knownNames.has(app.selected)) h.set('name', knownNames.get(app.selected));
    if (app.fleet.size) h.set('fleet', [...app.fleet].join(','));
    if (app.mode === 'fleet') h.set('mode', 'fleet');
    const s = h.toString();
    history.replaceState(null, '', s ? `#${s}` : location.pathname + location.search);
  }

  function select(id) {
    app.selected = id;
    setMode('single');
    attachMain();
    renderSessions();
    writeHash();
  }

  function attachMain() {
    const want = app.mode === 'single' ? app.selected : null;
    const cur = mainView.feed;
    if (cur && cur.id === want) return;
    mainView.setFeed(null);
    releaseFeed(cur);
    if (want) mainView.setFeed(acquireFeed(want));
    rebalance();
    markUi();
  }

  function setMode(mode) {
    if (app.mode === mode && (mode !== 'fleet' || app.tiles.size)) return;
    app.mode = mode;
    debug.mode = mode;
    $('mode-single').classList.toggle('active', mode === 'single');
    $('mode-fleet').classList.toggle('active', mode === 'fleet');
    $('view-single').hidden = mode !== 'single';
    $('view-fleet').hidden = mode !== 'fleet';
    attachMain();
    renderFleet();
    writeHash();
    markUi();
  }

  // -- session list
  let listTimer = null;

  function refreshSessionsSoon() {
    clearTimeout(listTimer);
    listTimer = setTimeout(refreshSessions, 50);
  }

  async function refreshSessions() {
    clearTimeout(listTimer);
    try {
      const r = await getJSON('/v1/sessions');
      app.sessions = r.body.sessions;
      debug.sessionsListed = app.sessions.length;
      setAuthProblem(null);
      serverSeen(true);
      followSuccessors();
      renderSessions();
      openFirstOnce();
      if (app.mode === 'fleet') renderFleet();
    } catch (e) {
      if (e.status === 401) {
        // Reachable, but it will not say what it holds without a token it knows.
        app.sessions = [];
        debug.sessionsListed = 0;
        setAuthProblem(auth.token ? 'rejected' : 'missing');
        serverSeen(true);
        renderSessions();
      } else serverSeen(false);
    }
    listTimer = setTimeout(refreshSessions, app.serverOk ? LIST_MS : 1000);
  }

  function setAuthProblem(p) {
    if (app.authProblem === p) return;
    app.authProblem = p;
    debug.authProblem = p;
    $('server-status').classList.toggle('auth', !!p);
    markUi();
  }

  function serverSeen(ok) {
    if (app.serverOk === ok) return;
    const wasDown = app.serverOk === false;
    app.serverOk = ok;
    debug.serverOk = ok;
    const box = $('server-status');
    box.classList.toggle('ok', ok);
    box.classList.toggle('down', !ok);
    markUi();
    if (ok && wasDown) refreshSessionsSoon(); // the server is back: re-read the list now
  }

  const listItems = new Map();
  const knownNames = new Map(); // id → name of every session seen in a listing

  /**
   * A watched session that left the list is replaced by the newest listed session of the same
   * name (a robot that started over, as the demo's robots do after each run).
   */
  /** The landing page shows a map, not an empty canvas: with nothing asked for, the newest
   *  session is opened, once (later choices are the user's). */
  let openedFirst = false;
  function openFirstOnce() {
    if (openedFirst || app.selected || app.mode !== 'single' || !app.sessions.length) return;
    openedFirst = true;
    const newest = app.sessions.reduce((a, b) => (b.created_at > a.created_at ? b : a));
    select(newest.id);
  }

  function followSuccessors() {
    const present = new Set();
    const newest = new Map();
    for (const s of app.sessions) {
      present.add(s.id);
      if (s.name) {
        knownNames.set(s.id, s.name);
        const cur = newest.get(s.name);
        if (!cur || s.created_at >= cur.created_at) newest.set(s.name, s);
      }
    }
    const successor = (id) => {
      if (present.has(id)) return null;
      const name = knownNames.get(id);
      const next = name ? newest.get(name) : null;
      return next && next.id !== id ? next.id : null;
    };
    let changed = false;
    const fleet = [...app.fleet].map((id) => successor(id) || id);
    if (fleet.some((id) => !app.fleet.has(id))) {
      app.fleet = new Set(fleet); // same order, successors in place
      changed = true;
    }
    const next = app.selected ? successor(app.selected) : null;
    if (next) {
      app.selected = next;
      attachMain();
      changed = true;
    }
    if (changed) writeHash();
  }

  function renderSessions() {
    const ul = $('sessions');
    const seen = new Set();
    for (const s of app.sessions) {
      seen.add(s.id);
      let item = listItems.get(s.id);
      if (!item) {
        const li = el('li');
        li.dataset.testid = 'session-item';
        li.dataset.sessionId = s.id;
        const box = el('input');
        box.type = 'checkbox';
        box.title = 'Show in the fleet view';
        box.dataset.testid = 'fleet-checkbox';
        box.addEventListener('click', (e) => e.stopPropagation());
        box.addEventListener('change', () => {
          if (box.checked) app.fleet.add(s.id);
          else app.fleet.delete(s.id);
          writeHash();
          if (app.mode === 'fleet') renderFleet();
        });
        const name = el('div', 'name');
        const meta = el('div', 'meta');
        const lm = el('b');
        lm.dataset.field = 'landmarks';
        const pv = el('b');
        pv.dataset.field = 'provisional';
        const st = el('b');
        st.dataset.field = 'steps';
        const pSpan = el('span', 'p');
        pSpan.append(pv, ' provisional');
        meta.append(lm, ' landmarks · ', pSpan, ' · ', st, ' steps');
        li.append(box, name, meta);
        li.addEventListener('click', () => select(s.id));
        item = { li, box, name, lm, pv, st };
        listItems.set(s.id, item);
      }
      item.name.textContent = sessionName(s);
      item.name.title = s.id;
      item.lm.textContent = String(s.landmarks);
      item.pv.textContent = String(s.provisional);
      item.st.textContent = String(s.steps);
      item.box.checked = app.fleet.has(s.id);
      item.li.classList.toggle('selected', s.id === app.selected);
      ul.append(item.li); // keeps the server's order
    }
    for (const [id, item] of listItems) {
      if (!seen.has(id)) {
        item.li.remove();
        listItems.delete(id);
      }
    }
    $('session-count').textContent = String(app.sessions.length);
    $('sessions-empty').hidden = app.sessions.length > 0 || !!app.authProblem;
    $('sessions-auth').hidden = !app.authProblem;
    markUi();
  }

  // -- fleet
  function renderFleet() {
    const grid = $('fleet-grid');
    let ids = [];
    if (app.mode === 'fleet') {
      const known = new Set(app.sessions.map((s) => s.id));
      ids = app.fleet.size ? [...app.fleet].filter((id) => known.has(id) || app.tiles.has(id)) : app.sessions.slice(0, FLEET_AUTO_MAX).map((s) => s.id);
    }
    $('fleet-hint').textContent = app.fleet.size ? `${ids.length} ticked session${ids.length === 1 ? '' : 's'}` : `all sessions (up to ${FLEET_AUTO_MAX}); tick sessions to choose`;
    const keep = new Set(ids);
    for (const [id, t] of app.tiles) {
      if (!keep.has(id)) {
        t.view.destroy();
        releaseFeed(t.feed);
        t.root.remove();
        app.tiles.delete(id);
      }
    }
    for (const id of ids) {
      let t = app.tiles.get(id);
      if (!t) {
        const root = el('div', 'tile');
        root.dataset.testid = 'fleet-tile';
        root.dataset.sessionId = id;
        const head = el('header');
        const transport = el('span', 'tdot');
        transport.dataset.testid = 'tile-transport';
        const name = el('span', 'name');
        name.title = 'Open this map';
        name.addEventListener('click', () => select(id));
        const counts = el('span', 'counts');
        const fit = el('button', null, 'Fit');
        fit.type = 'button';
        fit.title = 'Fit the whole map';
        head.append(transport, name, counts, fit);
        const wrap = el('div', 'canvas-wrap');
        const canvas = el('canvas');
        wrap.append(canvas);
        root.append(head, wrap);
        grid.append(root);
        const view = new MapView(canvas);
        fit.addEventListener('click', () => view.setAuto(true));
        const feed = acquireFeed(id);
        view.setFeed(feed);
        t = { root, view, feed, name, counts, transport };
        app.tiles.set(id, t);
      }
      grid.append(t.root);
    }
    app.tileOrder = ids;
    debug.fleet = ids.map((id) => {
      const old = debug.fleet.find((x) => x.id === id);
      return old || { id, drawnLandmarks: 0, drawnProvisional: 0, frames: 0, lastSeq: -1 };
    });
    let empty = grid.querySelector('.fleet-empty');
    if (!ids.length && app.mode === 'fleet') {
      if (!empty) grid.append(el('div', 'fleet-empty', 'No sessions to show.'));
    } else if (empty) empty.remove();
    rebalance();
    markUi();
  }

  // -- texts (once per frame at most)
  const TRANSPORT_TEXT = {
    idle: 'idle',
    connecting: 'connecting…',
    sse: 'live · SSE',
    poll: 'live · polling 0.5 s',
    down: 'server unreachable · retrying',
    gone: 'session no longer exists',
  };

  function transportClass(t) {
    return t === 'sse' ? 'sse' : t === 'poll' ? 'poll' : t === 'down' ? 'down' : t === 'gone' ? 'gone' : '';
  }

  function updateTexts() {
    const box = $('server-status');
    box.querySelector('.text').textContent =
      app.authProblem === 'missing' ? 'token needed'
        : app.authProblem === 'rejected' ? 'token not accepted'
        : app.serverOk == null ? 'connecting…' : app.serverOk ? `server connected · ${app.sessions.length} session${app.sessions.length === 1 ? '' : 's'}` : 'server unreachable · retrying';

    const f = mainView.feed;
    const info = f ? app.sessions.find((s) => s.id === f.id) : null;
    $('map-title').textContent = f ? (info ? sessionName(info) : `session ${shortId(f.id)}`) : 'No session selected';
    // A windowed map: the landmarks held (those around the view) of the session's total.
    const total = f && f.windowed() ? f.stats.landmarks + (f.stats.provisional || 0) : null;
    $('landmark-count').textContent = f ? (total == null ? String(f.landmarks.length) : `${f.landmarks.length} of ${total}`) : '0';
    $('confirmed-count').textContent = String(f ? f.confirmed : 0);
    $('provisional-count').textContent = String(f ? f.provisional : 0);
    $('seq').textContent = f && f.seq != null ? String(f.seq) : '–';
    const points = f ? f.robots.reduce((n, r) => n + r.traj.length / 2, f.traj.length / 2) : 0;
    $('poses').textContent = String(points);
    const tr = $('transport');
    const t = f ? f.transport : 'idle';
    tr.textContent = TRANSPORT_TEXT[t] || t;
    tr.className = `transport ${transportClass(t)}`;
    const overlay = $('map-overlay');
    overlay.textContent = !f ? 'Choose a session on the left.' : f.gone ? 'This session no longer exists on the server.' : !f.loaded ? 'Loading…' : '';
    overlay.hidden = overlay.textContent === '';

    $('details').hidden = !f;
    if (f) {
      const s = f.stats;
      const sg = s && s.sightings;
      $('st-steps').textContent = s ? String(s.steps_applied) : '–';
      $('st-batches').textContent = s ? String(s.batches) : '–';
      $('st-sightings').textContent = sg ? `${sg.updated + sg.created + sg.provisional} applied` : '–';
      $('st-rejected').textContent = sg ? `${sg.rejected} (${sg.rejected_outlier} outliers)` : '–';
      $('st-dim').textContent = s ? String(s.memory.state_dim) : '–';
      $('st-time').textContent = s ? `${fmt(s.timings.apply_mean_us, 0)} µs mean` : '–';
      $('st-nis').textContent = s ? fmt(s.nis_mean) : '–';
      drawNis($('nis'), f);
    }

    for (const t of app.tiles.values()) {
      const ff = t.feed;
      const inf = app.sessions.find((s) => s.id === ff.id);
      t.name.textContent = inf ? sessionName(inf) : `session ${shortId(ff.id)}`;
      t.counts.innerHTML = '';
      const b1 = el('b', null, String(ff.confirmed));
      const b2 = el('b', null, String(ff.provisional));
      const p = el('span', 'p');
      p.append(b2, ' prov.');
      t.counts.append(b1, ' landmarks · ', p, ` · seq ${ff.seq ?? '–'}`);
      t.transport.title = TRANSPORT_TEXT[ff.transport] || ff.transport;
      t.transport.dataset.transport = ff.transport;
      t.transport.className = `tdot ${transportClass(ff.transport)}`;
    }

    // Sessions being watched: their list entries follow the live data between list reads.
    for (const [id, item] of listItems) {
      const ff = feeds.get(id);
      if (!ff || !ff.loaded || ff.gone) continue;
      // A windowed map holds only the window: the session's counts come from its stats.
      const whole = ff.windowed();
      item.lm.textContent = String(whole ? ff.stats.landmarks : ff.confirmed);
      item.pv.textContent = String(whole ? ff.stats.provisional : ff.provisional);
      if (ff.stats && ff.stats.version >= ff.mapVersion) item.st.textContent = String(ff.stats.steps_applied);
    }
  }

  // ---------------------------------------------------------------- start
  function init() {
    mainView = new MapView($('map'), { main: true });
    $('fit').classList.add('active');
    $('fit').addEventListener('click', () => mainView.setAuto(true));
    $('mode-single').addEventListener('click', () => setMode('single'));
    $('mode-fleet').addEventListener('click', () => setMode('fleet'));
    window.addEventListener('keydown', (e) => {
      if (e.target instanceof HTMLInputElement) return;
      if (e.key === 'f' || e.key === 'F') {
        if (app.mode === 'single') mainView.setAuto(true);
        else for (const t of app.tiles.values()) t.view.setAuto(true);
      }
    });
    new ResizeObserver(() => markUi()).observe($('nis'));
    const mode = readHash();
    app.mode = null;
    setMode(mode);
    window.addEventListener('hashchange', () => {
      // A link with another token, opened in this tab: every request and stream starts over
      // with it.
      if (takeTokenFromHash()) location.reload();
      else applyHash();
    });
    refreshSessions();
  }

  init();
})();
