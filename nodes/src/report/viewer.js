/*
 * mvsflow point-cloud viewer.
 *
 * The HTML report inlines this script (and viewer.css), so it must work from
 * disk with no network, no libraries and no modules. Every
 * `<div class="cloud-viewer" data-clouds="ID">` becomes a WebGL 1 viewer for
 * the clouds in the JSON element ID:
 *
 *   {"clouds": [{name, shown, total, bbox: [[min xyz], [max xyz]],
 *                positions, colors, error, error_label, error_max}, ...]}
 *
 * positions: base64 little-endian uint16 x,y,z per point, quantised linearly
 * over bbox (0 = min, 65535 = max); colors: base64 uint8 r,g,b per point;
 * error (optional): base64 uint8 per point, 0..254 linear over
 * [0, error_max], 255 = unknown.
 *
 * For headless browser tests, window.mvsflowViewers holds one entry per
 * viewer describing its first frame, and the viewer element gets
 * data-drawn="1" once that frame is drawn ("0" if it cannot draw at all).
 */
(function () {
  'use strict';

  /** Background #1e1e1e as a byte; the self-test counts pixels that differ from it. */
  const CLEAR_BYTE = 0x1e;
  /** Vertical field of view, radians. */
  const FOVY = Math.PI / 4;
  /** Keeps the turntable off its poles, where the view basis degenerates. */
  const PITCH_LIMIT = Math.PI / 2 - 0.01;
  /** Dragging across the full canvas height turns the cloud half a revolution. */
  const ORBIT_PER_HEIGHT = Math.PI;
  /** Distance factor per wheel pixel: one 100 px notch dollies by about 16 %. */
  const WHEEL_ZOOM = 0.0015;
  /** Dolly limits, in bbox radii, so the view can neither pass the target nor lose the cloud. */
  const MIN_DISTANCE = 0.01;
  const MAX_DISTANCE = 100;
  /** Slack around the bbox when fitting the view, so points do not touch the border. */
  const FIT_MARGIN = 1.1;
  const POINT_SIZES = { min: 1, max: 8, initial: 2 };
  /** Colour of points with no error; grey is off the ramp, so it cannot be misread as a value. */
  const UNKNOWN_GREY = 0.5;
  /** Stand-in colour when a cloud carries no usable colours. */
  const DEFAULT_COLOR = [0.85, 0.85, 0.85];
  const IS_LITTLE_ENDIAN = new Uint8Array(new Uint16Array([1]).buffer)[0] === 1;

  /**
   * Viridis as one degree-6 polynomial per channel (Matt Zucker's CC0 fit),
   * coefficients c0..c6. Perceptually uniform and colour-blind safe; the
   * shader and the legend both evaluate it, so the ramp bar matches the points.
   */
  const RAMP = [
    [0.2777273272234177, 0.005407344544966578, 0.3340998053353061],
    [0.1050930431085774, 1.404613529898575, 1.384590162594685],
    [-0.3308618287255563, 0.214847559468213, 0.09509516302823659],
    [-4.634230498983486, -5.799100973351585, -19.33244095627987],
    [6.228269936347081, 14.17993336680509, 56.69055260068105],
    [4.776384997670288, -13.74514537774601, -65.35303263337234],
    [-5.435455855934631, 4.645852612178535, 26.3124352495832],
  ];

  /**
   * Axis views: the looking direction and the screen-up axis that goes with it.
   * World coordinates follow OpenCV (y points down), so up is -Y, except when
   * looking along Y, where +Z (the usual camera forward) points up the screen.
   */
  const AXIS_VIEWS = [
    { label: '+X', forward: [1, 0, 0], up: [0, -1, 0] },
    { label: '+Y', forward: [0, 1, 0], up: [0, 0, 1] },
    { label: '+Z', forward: [0, 0, 1], up: [0, -1, 0] },
  ];
  /** The default view looks along +Z, like a camera at the world origin. */
  const DEFAULT_VIEW = AXIS_VIEWS[2];

  const add3 = (a, b) => [a[0] + b[0], a[1] + b[1], a[2] + b[2]];
  const sub3 = (a, b) => [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
  const scale3 = (a, k) => [a[0] * k, a[1] * k, a[2] * k];
  const dot3 = (a, b) => a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
  const cross3 = (a, b) => [
    a[1] * b[2] - a[2] * b[1],
    a[2] * b[0] - a[0] * b[2],
    a[0] * b[1] - a[1] * b[0],
  ];
  const length3 = (a) => Math.sqrt(dot3(a, a));
  const normalize3 = (a) => scale3(a, 1 / (length3(a) || 1));
  const clamp = (x, lo, hi) => Math.min(hi, Math.max(lo, x));

  /** Column-major 4x4 product a * b. */
  function multiply4(a, b) {
    const out = new Array(16);
    for (let col = 0; col < 4; col++) {
      for (let row = 0; row < 4; row++) {
        let sum = 0;
        for (let k = 0; k < 4; k++) sum += a[k * 4 + row] * b[col * 4 + k];
        out[col * 4 + row] = sum;
      }
    }
    return out;
  }

  function perspective(fovy, aspect, near, far) {
    const f = 1 / Math.tan(fovy / 2);
    const nf = 1 / (near - far);
    return [f / aspect, 0, 0, 0, 0, f, 0, 0, 0, 0, (far + near) * nf, -1, 0, 0, 2 * far * near * nf, 0];
  }

  /** World to eye for a camera at `eye` with right s, up u and forward f (orthonormal). */
  function lookMatrix(eye, s, u, f) {
    return [
      s[0], u[0], -f[0], 0,
      s[1], u[1], -f[1], 0,
      s[2], u[2], -f[2], 0,
      -dot3(s, eye), -dot3(u, eye), dot3(f, eye), 1,
    ];
  }

  /**
   * Maps the unit cube of normalised quantised positions onto the bbox.
   * The whole MVP is composed in doubles, so large world coordinates (e.g.
   * georeferenced scenes) keep their precision when it is rounded to float32.
   */
  function modelMatrix(box) {
    const s = box.size;
    return [s[0], 0, 0, 0, 0, s[1], 0, 0, 0, 0, s[2], 0, box.min[0], box.min[1], box.min[2], 1];
  }

  /** The ramp on the CPU, for the legend; same polynomial as the shader. */
  function rampColor(t) {
    return [0, 1, 2].map((channel) => {
      let value = 0;
      for (let i = RAMP.length - 1; i >= 0; i--) value = value * t + RAMP[i][channel];
      return clamp(value, 0, 1);
    });
  }

  const RAMP_CSS = 'linear-gradient(to right, ' + Array.from({ length: 11 }, (_, i) => {
    const rgb = rampColor(i / 10).map((c) => Math.round(c * 255));
    return `rgb(${rgb.join(', ')}) ${i * 10}%`;
  }).join(', ') + ')';

  const glslVec3 = (c) => `vec3(${c.map((x) => x.toFixed(8)).join(', ')})`;
  /** Horner form c0 + t * (c1 + t * (... + t * c6)). */
  const RAMP_GLSL = RAMP.reduceRight((inner, c) => (inner ? `${glslVec3(c)} + t * (${inner})` : glslVec3(c)), '');

  const VERTEX_SHADER = `
attribute vec3 aPosition;  // quantised position, normalised to the unit cube
attribute vec3 aColor;
attribute float aError;    // raw byte: 0..254 over [0, error_max], 255 unknown
uniform mat4 uMvp;         // unit cube to clip space
uniform float uPointSize;  // device pixels
uniform float uErrorMode;  // 1 colours by error, 0 by RGB
varying vec3 vColor;

vec3 ramp(float t) {
  return clamp(${RAMP_GLSL}, 0.0, 1.0);
}

void main() {
  gl_Position = uMvp * vec4(aPosition, 1.0);
  gl_PointSize = uPointSize;
  if (uErrorMode > 0.5) {
    vColor = aError > 254.5 ? vec3(${UNKNOWN_GREY.toFixed(2)}) : ramp(aError / 254.0);
  } else {
    vColor = aColor;
  }
}`;

  const FRAGMENT_SHADER = `
precision mediump float;
varying vec3 vColor;

void main() {
  // Round points: drop the corners of the square sprite.
  vec2 offset = gl_PointCoord - 0.5;
  if (dot(offset, offset) > 0.25) discard;
  gl_FragColor = vec4(vColor, 1.0);
}`;

  /** Fixed attribute slots; position takes 0, which some drivers require to be an enabled array. */
  const ATTRIBUTES = { aPosition: 0, aColor: 1, aError: 2 };

  function compileShader(gl, type, source) {
    const shader = gl.createShader(type);
    gl.shaderSource(shader, source);
    gl.compileShader(shader);
    if (!gl.getShaderParameter(shader, gl.COMPILE_STATUS) && !gl.isContextLost()) {
      throw new Error(`shader does not compile: ${gl.getShaderInfoLog(shader)}`);
    }
    return shader;
  }

  function linkProgram(gl) {
    const program = gl.createProgram();
    gl.attachShader(program, compileShader(gl, gl.VERTEX_SHADER, VERTEX_SHADER));
    gl.attachShader(program, compileShader(gl, gl.FRAGMENT_SHADER, FRAGMENT_SHADER));
    for (const name in ATTRIBUTES) gl.bindAttribLocation(program, ATTRIBUTES[name], name);
    gl.linkProgram(program);
    if (!gl.getProgramParameter(program, gl.LINK_STATUS) && !gl.isContextLost()) {
      throw new Error(`shaders do not link: ${gl.getProgramInfoLog(program)}`);
    }
    return program;
  }

  function createContext(canvas) {
    // preserveDrawingBuffer: screenshots and readPixels must see the last frame.
    const attributes = { alpha: false, antialias: true, depth: true, preserveDrawingBuffer: true };
    for (const name of ['webgl', 'experimental-webgl']) {
      try {
        const gl = canvas.getContext(name, attributes);
        if (gl) return gl;
      } catch (err) {
        // Some browsers throw rather than return null; try the next name.
      }
    }
    return null;
  }

  function decodeBase64(text) {
    const binary = atob(text);
    const bytes = new Uint8Array(binary.length);
    for (let i = 0; i < binary.length; i++) bytes[i] = binary.charCodeAt(i);
    return bytes;
  }

  /** The data is little-endian but WebGL reads attributes in host order. */
  function swapBytePairs(bytes) {
    for (let i = 0; i + 1 < bytes.length; i += 2) {
      const low = bytes[i];
      bytes[i] = bytes[i + 1];
      bytes[i + 1] = low;
    }
  }

  /** The bbox with derived centre and radius; a malformed one becomes the origin. */
  function parseBox(bbox) {
    const valid = Array.isArray(bbox) && bbox.length === 2 &&
      bbox.every((corner) => Array.isArray(corner) && corner.length === 3 && corner.every(Number.isFinite));
    const min = valid ? bbox[0].slice() : [0, 0, 0];
    const max = valid ? bbox[1].slice() : [0, 0, 0];
    const size = sub3(max, min);
    // A box that is a single point still needs a scale for fitting and dolly limits.
    const radius = length3(size) / 2 || 1;
    return { min, max, size, centre: scale3(add3(min, max), 0.5), radius };
  }

  function boxesOverlap(a, b) {
    return [0, 1, 2].every((k) => a.min[k] <= b.max[k] && b.min[k] <= a.max[k]);
  }

  /** "2400000" -> "2 400 000". */
  function groupDigits(n) {
    return String(Math.round(n)).replace(/\B(?=(\d{3})+(?!\d))/g, ' ');
  }

  function formatValue(x) {
    return Number.isFinite(x) ? String(Number(x.toPrecision(3))) : '?';
  }

  function cloudName(cloud, index) {
    return typeof cloud.name === 'string' && cloud.name ? cloud.name : `cloud ${index + 1}`;
  }

  /** createElement with properties (attributes where no property exists) and children. */
  function el(tag, props, children) {
    const node = document.createElement(tag);
    for (const key in props || {}) {
      if (key === 'text') node.textContent = props[key];
      else if (key in node) node[key] = props[key];
      else node.setAttribute(key, props[key]);
    }
    for (const child of children || []) node.append(child);
    return node;
  }

  /** The clouds named by `data-clouds`, or null when the data is missing or malformed. */
  function readClouds(root) {
    const source = document.getElementById(root.dataset.clouds || '');
    if (!source) return null;
    let data;
    try {
      data = JSON.parse(source.textContent);
    } catch (err) {
      return null;
    }
    if (!data || !Array.isArray(data.clouds)) return null;
    return data.clouds.filter((cloud) => cloud && typeof cloud === 'object');
  }

  /**
   * Turntable camera: yaw turns about the fixed `up` axis, pitch tilts toward
   * it, and yaw = pitch = 0 looks along `forward`. Turntable rather than
   * trackball, so the scene's up direction stays up on screen.
   */
  class Camera {
    constructor() {
      this.target = [0, 0, 0];
      this.distance = 1;
      this.setAxes(DEFAULT_VIEW);
    }

    setAxes(view) {
      this.up = view.up;
      this.forward = view.forward;
      this.right = cross3(view.forward, view.up);
      this.yaw = 0;
      this.pitch = 0;
    }

    /** Unit looking direction; positive pitch looks down onto the target. */
    direction() {
      const horizontal = add3(scale3(this.forward, Math.cos(this.yaw)), scale3(this.right, Math.sin(this.yaw)));
      return add3(scale3(horizontal, Math.cos(this.pitch)), scale3(this.up, -Math.sin(this.pitch)));
    }

    /** Forward f, screen right s and screen up u. */
    basis() {
      const f = this.direction();
      const s = normalize3(cross3(f, this.up));
      return { f, s, u: cross3(s, f) };
    }

    eye() {
      return sub3(this.target, scale3(this.direction(), this.distance));
    }

    orbit(dYaw, dPitch) {
      this.yaw = (this.yaw + dYaw) % (2 * Math.PI);
      this.pitch = clamp(this.pitch + dPitch, -PITCH_LIMIT, PITCH_LIMIT);
    }

    /** Moves the target by dx along screen right and dy along screen up (world units). */
    pan(dx, dy) {
      const { s, u } = this.basis();
      this.target = add3(this.target, add3(scale3(s, dx), scale3(u, dy)));
    }

    viewMatrix() {
      const { f, s, u } = this.basis();
      return lookMatrix(this.eye(), s, u, f);
    }

    /** Centres on the box and backs off until all eight corners are inside the frustum. */
    fit(box, aspect) {
      this.target = box.centre.slice();
      const { f, s, u } = this.basis();
      const tanY = Math.tan(FOVY / 2);
      const tanX = tanY * aspect;
      let distance = 0;
      for (let i = 0; i < 8; i++) {
        const corner = [0, 1, 2].map((k) => ((i >> k) & 1 ? box.max[k] : box.min[k]));
        const p = sub3(corner, box.centre);
        const depth = dot3(p, f);
        distance = Math.max(distance, Math.abs(dot3(p, s)) / tanX - depth, Math.abs(dot3(p, u)) / tanY - depth);
      }
      this.distance = distance > 0 ? distance * FIT_MARGIN : box.radius / Math.sin(FOVY / 2);
    }
  }

  class CloudViewer {
    /** Builds the viewer inside `root`; `entry` is this viewer's window.mvsflowViewers record. */
    constructor(root, entry) {
      this.root = root;
      this.entry = entry;
      this.camera = new Camera();
      this.cloudIndex = -1;
      this.mode = 'rgb';
      this.pointSize = POINT_SIZES.initial;
      this.frameRequested = false;
      this.pointers = new Map();
      this.gesture = null;

      // Anything the report put inside (e.g. a no-script note) is replaced.
      root.textContent = '';
      const clouds = readClouds(root);
      if (!clouds) {
        this.fail('The point cloud data is missing or malformed.');
        return;
      }
      if (clouds.length === 0) {
        this.fail('No point clouds to show.');
        return;
      }
      this.clouds = clouds;

      this.canvas = el('canvas', {
        className: 'cv-canvas',
        title: 'Drag: orbit \u00b7 right or shift drag: pan \u00b7 wheel or pinch: zoom \u00b7 double-click: reset',
      });
      this.message = el('div', { className: 'cv-message', hidden: true });
      const stage = el('div', { className: 'cv-stage' }, [this.canvas, this.message]);
      root.append(stage);
      this.gl = createContext(this.canvas);
      if (!this.gl) {
        stage.remove();
        this.fail('This browser cannot show the point cloud: WebGL is not available.');
        return;
      }
      entry.webgl = true;
      try {
        this.initGl();
      } catch (err) {
        stage.remove();
        this.fail(`This browser cannot show the point cloud: ${err.message}`);
        return;
      }

      this.buildControls();
      this.bindEvents();
      this.selectCloud(0);
      // Draw the first frame now rather than on the next animation frame, so
      // the self-test result is there by the time the load event fires.
      this.render();
    }

    /** Shows `text` instead of the viewer; data-drawn="0" tells tests the viewer gave up. */
    fail(text) {
      this.root.append(el('div', { className: 'cv-fallback', text }));
      this.root.dataset.drawn = '0';
    }

    /** (Re)creates the GL state; also runs after a lost context is restored. */
    initGl() {
      const gl = this.gl;
      this.program = linkProgram(gl);
      this.uniforms = {};
      for (const name of ['uMvp', 'uPointSize', 'uErrorMode']) {
        this.uniforms[name] = gl.getUniformLocation(this.program, name);
      }
      // Buffers die with the context, so clouds are uploaded again on demand.
      this.cache = [];
      gl.enable(gl.DEPTH_TEST);
      gl.clearColor(CLEAR_BYTE / 255, CLEAR_BYTE / 255, CLEAR_BYTE / 255, 1);
    }

    buildControls() {
      this.cloudSelect = el('select', { 'aria-label': 'Point cloud' },
        this.clouds.map((cloud, i) => el('option', { value: String(i), text: cloudName(cloud, i) })));
      this.errorOption = el('option', { value: 'error', text: 'Error' });
      this.modeSelect = el('select', { 'aria-label': 'Colour by' },
        [el('option', { value: 'rgb', text: 'RGB' }), this.errorOption]);
      this.sizeInput = el('input', {
        type: 'range',
        min: String(POINT_SIZES.min),
        max: String(POINT_SIZES.max),
        step: '1',
        value: String(this.pointSize),
        'aria-label': 'Point size',
      });
      this.sizeText = el('span', { className: 'cv-size', text: `${this.pointSize} px` });
      const resetButton = el('button', { type: 'button', text: 'Reset view', title: 'Fit the cloud (or double-click the view)' });
      const axisButtons = AXIS_VIEWS.map((view) => {
        const button = el('button', { type: 'button', text: view.label, title: `Look along ${view.label}` });
        button.addEventListener('click', () => this.setView(view));
        return button;
      });

      this.countText = el('span', { className: 'cv-count' });
      this.rampMax = el('span');
      this.rampLabel = el('span', { className: 'cv-ramp-label' });
      this.unknownKey = el('span', { className: 'cv-unknown' }, [el('span', { className: 'cv-swatch' }), 'no error known']);
      this.rampKey = el('span', { className: 'cv-ramp-key' }, [
        el('span', { text: '0' }),
        el('span', { className: 'cv-ramp', style: `background: ${RAMP_CSS}` }),
        this.rampMax,
        this.rampLabel,
        this.unknownKey,
      ]);

      this.root.append(
        el('div', { className: 'cv-controls' }, [
          el('label', { hidden: this.clouds.length < 2 }, ['Cloud', this.cloudSelect]),
          el('label', {}, ['Colour', this.modeSelect]),
          el('label', {}, ['Size', this.sizeInput, this.sizeText]),
          resetButton,
          el('span', { className: 'cv-axes' }, ['View'].concat(axisButtons)),
        ]),
        el('div', { className: 'cv-legend' }, [this.countText, this.rampKey]),
      );

      this.cloudSelect.addEventListener('change', () => this.selectCloud(Number(this.cloudSelect.value)));
      this.modeSelect.addEventListener('change', () => {
        this.mode = this.modeSelect.value;
        this.updateLegend();
        this.requestRender();
      });
      this.sizeInput.addEventListener('input', () => {
        this.pointSize = Number(this.sizeInput.value);
        this.sizeText.textContent = `${this.pointSize} px`;
        this.requestRender();
      });
      resetButton.addEventListener('click', () => this.setView(DEFAULT_VIEW));
    }

    bindEvents() {
      const canvas = this.canvas;
      canvas.addEventListener('pointerdown', (e) => this.onPointerDown(e));
      canvas.addEventListener('pointermove', (e) => this.onPointerMove(e));
      canvas.addEventListener('pointerup', (e) => this.onPointerUp(e));
      canvas.addEventListener('pointercancel', (e) => this.onPointerUp(e));
      // passive: false, or the page would scroll instead of the view zooming.
      canvas.addEventListener('wheel', (e) => this.onWheel(e), { passive: false });
      canvas.addEventListener('dblclick', () => this.setView(DEFAULT_VIEW));
      // The right button pans, so its menu would get in the way.
      canvas.addEventListener('contextmenu', (e) => e.preventDefault());
      canvas.addEventListener('webglcontextlost', (e) => e.preventDefault());
      canvas.addEventListener('webglcontextrestored', () => {
        this.initGl();
        this.requestRender();
      });
      if (typeof ResizeObserver === 'function') {
        new ResizeObserver(() => this.requestRender()).observe(canvas);
      } else {
        window.addEventListener('resize', () => this.requestRender());
      }
    }

    /** Decodes and uploads cloud `index` the first time it is needed. */
    cloudData(index) {
      if (this.cache[index]) return this.cache[index];
      const cloud = this.clouds[index];
      const data = { box: parseBox(cloud.bbox), count: 0, position: null, color: null, error: null, hasUnknown: false, problem: null };
      let positions = new Uint8Array(0);
      let colors = null;
      let errors = null;
      try {
        positions = decodeBase64(cloud.positions || '');
        if (cloud.colors) colors = decodeBase64(cloud.colors);
        if (cloud.error) errors = decodeBase64(cloud.error);
      } catch (err) {
        // atob rejects malformed base64; the cloud is then shown as empty.
        positions = new Uint8Array(0);
        data.problem = 'its data could not be decoded';
      }
      const count = Math.floor(positions.length / 6);
      data.count = count;
      if (count > 0) {
        if (!IS_LITTLE_ENDIAN) swapBytePairs(positions);
        data.position = this.upload(positions.subarray(0, count * 6));
        if (colors && colors.length >= count * 3) data.color = this.upload(colors.subarray(0, count * 3));
        if (errors && errors.length >= count) {
          errors = errors.subarray(0, count);
          data.error = this.upload(errors);
          data.hasUnknown = errors.indexOf(255) !== -1;
        }
      }
      this.cache[index] = data;
      return data;
    }

    upload(bytes) {
      const gl = this.gl;
      const buffer = gl.createBuffer();
      gl.bindBuffer(gl.ARRAY_BUFFER, buffer);
      gl.bufferData(gl.ARRAY_BUFFER, bytes, gl.STATIC_DRAW);
      return buffer;
    }

    selectCloud(index) {
      const previous = this.cloudIndex >= 0 ? this.cloudData(this.cloudIndex).box : null;
      this.cloudIndex = index;
      this.cloudSelect.value = String(index);
      const data = this.cloudData(index);
      this.errorOption.disabled = !data.error;
      if (!data.error) this.mode = 'rgb';
      this.modeSelect.value = this.mode;
      // Clouds of one scene keep the viewpoint, so they can be compared by
      // switching; a cloud elsewhere gets a fresh fit.
      if (!previous || !boxesOverlap(previous, data.box)) this.setView(DEFAULT_VIEW);
      const cloud = this.clouds[index];
      this.message.hidden = data.count > 0;
      this.message.textContent = `${cloudName(cloud, index)}: ${data.problem || 'this cloud has no points'}.`;
      this.updateLegend();
      this.requestRender();
    }

    updateLegend() {
      const cloud = this.clouds[this.cloudIndex];
      const data = this.cloudData(this.cloudIndex);
      const total = Number.isFinite(cloud.total) ? cloud.total : data.count;
      this.countText.textContent = total > data.count
        ? `${groupDigits(data.count)} of ${groupDigits(total)} points shown`
        : `${groupDigits(data.count)} points`;
      this.rampKey.hidden = this.mode !== 'error';
      this.rampMax.textContent = formatValue(cloud.error_max);
      this.rampLabel.textContent = cloud.error_label || 'error';
      this.unknownKey.hidden = !data.hasUnknown;
    }

    setView(view) {
      const canvas = this.canvas;
      const aspect = canvas.clientWidth > 0 && canvas.clientHeight > 0 ? canvas.clientWidth / canvas.clientHeight : 2;
      this.camera.setAxes(view);
      this.camera.fit(this.cloudData(this.cloudIndex).box, aspect);
      this.requestRender();
    }

    onPointerDown(e) {
      try {
        this.canvas.setPointerCapture(e.pointerId);
      } catch (err) {
        // Synthetic events (tests) have no active pointer to capture.
      }
      this.pointers.set(e.pointerId, { x: e.clientX, y: e.clientY });
      if (this.pointers.size >= 2) this.gesture = 'pinch';
      else this.gesture = e.button !== 0 || e.shiftKey ? 'pan' : 'orbit';
      this.canvas.classList.add('cv-dragging');
    }

    onPointerMove(e) {
      const pointer = this.pointers.get(e.pointerId);
      if (!pointer) return;
      const before = this.gesture === 'pinch' ? this.pinchState() : null;
      const dx = e.clientX - pointer.x;
      const dy = e.clientY - pointer.y;
      pointer.x = e.clientX;
      pointer.y = e.clientY;
      if (this.gesture === 'pinch') {
        const after = this.pinchState();
        if (before.spread > 0 && after.spread > 0) this.zoom(before.spread / after.spread);
        this.pan(after.x - before.x, after.y - before.y);
      } else if (this.gesture === 'pan') {
        this.pan(dx, dy);
      } else {
        const perPixel = ORBIT_PER_HEIGHT / (this.canvas.clientHeight || 1);
        this.camera.orbit(dx * perPixel, dy * perPixel);
      }
      this.requestRender();
    }

    onPointerUp(e) {
      this.pointers.delete(e.pointerId);
      // Lifting one finger of a pinch carries on as an orbit with the other.
      if (this.pointers.size === 1) this.gesture = 'orbit';
      if (this.pointers.size === 0) {
        this.gesture = null;
        this.canvas.classList.remove('cv-dragging');
      }
    }

    /** Midpoint and spread of the first two pointers (a pinch). */
    pinchState() {
      const [a, b] = Array.from(this.pointers.values());
      if (!a || !b) return { x: 0, y: 0, spread: 0 };
      return { x: (a.x + b.x) / 2, y: (a.y + b.y) / 2, spread: Math.hypot(a.x - b.x, a.y - b.y) };
    }

    onWheel(e) {
      e.preventDefault();
      const pixels = e.deltaMode === 1 ? 16 : e.deltaMode === 2 ? this.canvas.clientHeight : 1;
      this.zoom(Math.exp(e.deltaY * pixels * WHEEL_ZOOM));
      this.requestRender();
    }

    /** Dollies toward (factor < 1) or away from the target. */
    zoom(factor) {
      const radius = this.cloudData(this.cloudIndex).box.radius;
      this.camera.distance = clamp(this.camera.distance * factor, radius * MIN_DISTANCE, radius * MAX_DISTANCE);
    }

    /** Pans so the scene under the cursor follows a drag of (dx, dy) CSS pixels. */
    pan(dx, dy) {
      const worldPerPixel = 2 * this.camera.distance * Math.tan(FOVY / 2) / (this.canvas.clientHeight || 1);
      this.camera.pan(-dx * worldPerPixel, dy * worldPerPixel);
    }

    /** Renders on demand: at most one frame per animation frame, none while idle. */
    requestRender() {
      if (this.frameRequested) return;
      this.frameRequested = true;
      requestAnimationFrame(() => {
        if (this.frameRequested) this.render();
      });
    }

    render() {
      this.frameRequested = false;
      const gl = this.gl;
      const canvas = this.canvas;
      if (gl.isContextLost()) return;
      const dpr = window.devicePixelRatio || 1;
      const width = Math.max(1, Math.round(canvas.clientWidth * dpr));
      const height = Math.max(1, Math.round(canvas.clientHeight * dpr));
      if (canvas.width !== width || canvas.height !== height) {
        canvas.width = width;
        canvas.height = height;
      }
      gl.viewport(0, 0, gl.drawingBufferWidth, gl.drawingBufferHeight);
      gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT);
      const data = this.cloudData(this.cloudIndex);
      if (data.count > 0) this.drawPoints(data, width / height, dpr);
      if (!this.entry.drawn) this.selfTest(data.count);
    }

    drawPoints(data, aspect, dpr) {
      const gl = this.gl;
      const box = data.box;
      // The depth range covers the box's bounding sphere, with slack for rounding.
      const far = length3(sub3(this.camera.eye(), box.centre)) + box.radius * 1.01;
      const near = far / 2000;
      const mvp = multiply4(perspective(FOVY, aspect, near, far), multiply4(this.camera.viewMatrix(), modelMatrix(box)));
      gl.useProgram(this.program);
      gl.uniformMatrix4fv(this.uniforms.uMvp, false, new Float32Array(mvp));
      gl.uniform1f(this.uniforms.uPointSize, this.pointSize * dpr);
      gl.uniform1f(this.uniforms.uErrorMode, this.mode === 'error' ? 1 : 0);
      this.bindAttribute(ATTRIBUTES.aPosition, data.position, 3, gl.UNSIGNED_SHORT, true);
      this.bindAttribute(ATTRIBUTES.aColor, data.color, 3, gl.UNSIGNED_BYTE, true, DEFAULT_COLOR);
      this.bindAttribute(ATTRIBUTES.aError, data.error, 1, gl.UNSIGNED_BYTE, false, [255]);
      gl.drawArrays(gl.POINTS, 0, data.count);
    }

    /** Feeds attribute `slot` from `buffer`, or `constant` when the cloud lacks that data. */
    bindAttribute(slot, buffer, size, type, normalized, constant) {
      const gl = this.gl;
      if (buffer) {
        gl.bindBuffer(gl.ARRAY_BUFFER, buffer);
        gl.enableVertexAttribArray(slot);
        gl.vertexAttribPointer(slot, size, type, normalized, 0, 0);
      } else {
        gl.disableVertexAttribArray(slot);
        gl.vertexAttrib4f(slot, constant[0], constant[1] || 0, constant[2] || 0, 1);
      }
    }

    /** Records what the first frame drew, for headless browser tests. */
    selfTest(count) {
      const gl = this.gl;
      const width = gl.drawingBufferWidth;
      const height = gl.drawingBufferHeight;
      const pixels = new Uint8Array(width * height * 4);
      gl.readPixels(0, 0, width, height, gl.RGBA, gl.UNSIGNED_BYTE, pixels);
      let nonBackground = 0;
      for (let i = 0; i < pixels.length; i += 4) {
        if (pixels[i] !== CLEAR_BYTE || pixels[i + 1] !== CLEAR_BYTE || pixels[i + 2] !== CLEAR_BYTE) nonBackground++;
      }
      Object.assign(this.entry, {
        cloud: cloudName(this.clouds[this.cloudIndex], this.cloudIndex),
        points: count,
        drawn: true,
        nonBackground,
      });
      this.root.dataset.drawn = '1';
    }
  }

  function initAll() {
    const entries = [];
    window.mvsflowViewers = entries;
    for (const root of document.querySelectorAll('.cloud-viewer')) {
      const entry = { cloud: null, points: 0, drawn: false, nonBackground: 0, webgl: false };
      entries.push(entry);
      try {
        // The viewer lives on through its event listeners.
        new CloudViewer(root, entry);
      } catch (err) {
        // One broken viewer must not stop the others, but the error still
        // reaches the console (and any test watching it).
        root.dataset.drawn = '0';
        setTimeout(() => {
          throw err;
        });
      }
    }
  }

  if (document.readyState === 'loading') {
    document.addEventListener('DOMContentLoaded', initAll);
  } else {
    initAll();
  }
})();
