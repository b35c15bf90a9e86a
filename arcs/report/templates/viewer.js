/* ARCS report: a small offline 3D point viewer (canvas 2D, z-buffered).
 *
 * Each canvas.v3d element (attribute data-src = ID) reads the JSON in
 * the application/json script element with that id: {n, xyz (base64 float32 LE,
 * centred, metres, survey frame ENU), cls (base64 uint8), colours, lows:
 * [{p: underside [x,y,z], q: road below it, label}], col (base64 uint8 palette
 * index: height ramp for overhead points), ramp (its labels)}.  Drag to orbit, shift-drag (or right-drag) to pan,
 * wheel to zoom, double-click to reset.  Orthographic projection, z up.
 * Errors go to #js-errors so headless tests can read them from the DOM.
 */
(function () {
  "use strict";
  var errBox = null;
  function report(msg) {
    errBox = errBox || document.getElementById("js-errors");
    if (errBox) { errBox.hidden = false; errBox.textContent += msg + "\n"; }
  }
  window.addEventListener("error", function (e) { report("error: " + e.message); });

  function b64bytes(s) {
    var bin = atob(s), u = new Uint8Array(bin.length);
    for (var i = 0; i < bin.length; i++) u[i] = bin.charCodeAt(i);
    return u;
  }
  function hexrgb(h) {
    return [parseInt(h.substr(1, 2), 16), parseInt(h.substr(3, 2), 16), parseInt(h.substr(5, 2), 16)];
  }

  function Viewer(canvas, data) {
    this.c = canvas;
    this.ctx = canvas.getContext("2d");
    this.n = data.n;
    this.xyz = new Float32Array(b64bytes(data.xyz).buffer);
    this.cls = b64bytes(data.cls);
    // palette index per point (class colour or height ramp); class colours when absent
    this.col = data.col ? b64bytes(data.col) : this.cls;
    this.byHeight = !!data.col;
    this.ramp = data.ramp || [];
    this.rgb = data.colours.map(hexrgb);
    this.lows = data.lows || [];
    var r = 0;
    for (var i = 0; i < this.n * 3; i++) r = Math.max(r, Math.abs(this.xyz[i]));
    this.radius = r || 1;
    this.hidden = {};  // class code -> true when switched off
    this.reset();
    this.bind();
  }
  Viewer.prototype.reset = function () {
    this.yaw = -0.6; this.pitch = 0.45; this.zoom = 1.0; this.panx = 0; this.pany = 0;
  };
  Viewer.prototype.resize = function () {
    var dpr = window.devicePixelRatio || 1, w = this.c.clientWidth || 760, h = this.c.clientHeight || 420;
    if (this.c.width !== Math.round(w * dpr) || this.c.height !== Math.round(h * dpr)) {
      this.c.width = Math.round(w * dpr); this.c.height = Math.round(h * dpr);
    }
    this.dpr = dpr;
  };
  Viewer.prototype.project = function (x, y, z, s, W, H, out) {
    var cy = Math.cos(this.yaw), sy = Math.sin(this.yaw), cp = Math.cos(this.pitch), sp = Math.sin(this.pitch);
    var x1 = cy * x - sy * y, y1 = sy * x + cy * y;       // yaw about z
    var up = cp * z + sp * y1, depth = cp * y1 - sp * z;  // pitch about the screen x axis
    out[0] = W / 2 + (x1 * s) + this.panx; out[1] = H / 2 - (up * s) + this.pany; out[2] = depth;
  };
  Viewer.prototype.draw = function () {
    this.resize();
    var W = this.c.width, H = this.c.height, ctx = this.ctx;
    var img = ctx.createImageData(W, H), px = img.data, zb = new Float32Array(W * H);
    zb.fill(Infinity);
    for (var i = 0; i < px.length; i += 4) { px[i] = 255; px[i + 1] = 255; px[i + 2] = 255; px[i + 3] = 255; }
    var s = this.zoom * Math.min(0.45 * W, 0.8 * H) / this.radius;  // orthographic scale, px per m
    var cy = Math.cos(this.yaw), sy = Math.sin(this.yaw), cp = Math.cos(this.pitch), sp = Math.sin(this.pitch);
    var ps = Math.max(1, Math.round(1.5 * this.dpr)), xyz = this.xyz, cls = this.cls, rgb = this.rgb;
    var colix = this.col;
    for (var k = 0; k < this.n; k++) {
      var c = cls[k];
      if (this.hidden[c]) continue;
      var x = xyz[3 * k], y = xyz[3 * k + 1], z = xyz[3 * k + 2];
      var x1 = cy * x - sy * y, y1 = sy * x + cy * y;
      var sx = (W / 2 + x1 * s + this.panx) | 0, syy = (H / 2 - (cp * z + sp * y1) * s + this.pany) | 0;
      var d = cp * y1 - sp * z;
      var col = rgb[this.byHeight ? colix[k] : c] || rgb[0];
      // shade by depth so the structure reads as 3D
      var f = 0.75 + 0.25 * Math.max(-1, Math.min(1, -d / this.radius));
      for (var a = 0; a < ps; a++) {
        var yy = syy + a;
        if (yy < 0 || yy >= H) continue;
        for (var b = 0; b < ps; b++) {
          var xx = sx + b;
          if (xx < 0 || xx >= W) continue;
          var o = yy * W + xx;
          if (d < zb[o]) {
            zb[o] = d; px[4 * o] = col[0] * f; px[4 * o + 1] = col[1] * f; px[4 * o + 2] = col[2] * f;
          }
        }
      }
    }
    ctx.putImageData(img, 0, 0);
    var p = [0, 0, 0], q = [0, 0, 0];
    ctx.font = (12 * this.dpr) + "px sans-serif";
    for (var j = 0; j < this.lows.length; j++) {
      var L = this.lows[j];
      this.project(L.p[0], L.p[1], L.p[2], s, W, H, p);
      var F = L.q || [L.p[0], L.p[1], L.p[2] - 4.0];
      this.project(F[0], F[1], F[2], s, W, H, q);  // plumb line down to the road
      ctx.strokeStyle = "#d00000"; ctx.lineWidth = 2 * this.dpr;
      ctx.beginPath(); ctx.moveTo(p[0], p[1]); ctx.lineTo(q[0], q[1]); ctx.stroke();
      ctx.beginPath(); ctx.arc(p[0], p[1], 6 * this.dpr, 0, 2 * Math.PI); ctx.stroke();
      ctx.fillStyle = "#d00000"; ctx.fillText(L.label, p[0] + 9 * this.dpr, p[1] - 8 * this.dpr);
    }
    if (this.byHeight && this.ramp.length) {
      // height legend, top left: ramp swatches with their upper bounds
      ctx.font = (11 * this.dpr) + "px sans-serif";
      for (var r = 0; r < this.ramp.length; r++) {
        var c5 = this.rgb[5 + r] || [0, 0, 0], yy0 = (10 + 15 * r) * this.dpr;
        ctx.fillStyle = "rgb(" + c5[0] + "," + c5[1] + "," + c5[2] + ")";
        ctx.fillRect(8 * this.dpr, yy0, 10 * this.dpr, 10 * this.dpr);
        ctx.fillStyle = "#333"; ctx.fillText(this.ramp[r], 22 * this.dpr, yy0 + 9 * this.dpr);
      }
    }
    ctx.fillStyle = "#555"; ctx.font = (11 * this.dpr) + "px sans-serif";
    ctx.fillText("drag: orbit · shift-drag: pan · wheel: zoom · double-click: reset", 8 * this.dpr, H - 8 * this.dpr);
  };
  Viewer.prototype.bind = function () {
    var self = this, last = null, mode = null, pending = false;
    function redraw() {
      if (pending) return;
      pending = true;
      window.requestAnimationFrame(function () { pending = false; self.draw(); });
    }
    this.c.addEventListener("contextmenu", function (e) { e.preventDefault(); });
    this.c.addEventListener("mousedown", function (e) {
      last = [e.clientX, e.clientY]; mode = (e.shiftKey || e.button === 2) ? "pan" : "orbit"; e.preventDefault();
    });
    window.addEventListener("mouseup", function () { last = null; });
    window.addEventListener("mousemove", function (e) {
      if (!last) return;
      var dx = e.clientX - last[0], dy = e.clientY - last[1];
      last = [e.clientX, e.clientY];
      if (mode === "pan") { self.panx += dx * self.dpr; self.pany += dy * self.dpr; }
      else { self.yaw += dx * 0.01; self.pitch = Math.max(-1.55, Math.min(1.55, self.pitch + dy * 0.01)); }
      redraw();
    });
    this.c.addEventListener("wheel", function (e) {
      e.preventDefault(); self.zoom *= Math.exp(-e.deltaY * 0.001); redraw();
    }, { passive: false });
    this.c.addEventListener("dblclick", function () { self.reset(); redraw(); });
    var bar = this.c.parentNode.querySelector(".v3d-bar");
    if (bar) {
      bar.addEventListener("click", function (e) {
        var t = e.target, v = t.getAttribute("data-view"), c = t.getAttribute("data-cls");
        if (v === "top") { self.yaw = 0; self.pitch = 1.55; }
        else if (v === "side") { self.yaw = 0; self.pitch = 0; }
        else if (v === "along") { self.yaw = Math.PI / 2; self.pitch = 0.05; }
        else if (v === "reset") { self.reset(); }
        else if (v === "colour") { self.byHeight = !self.byHeight && self.col !== self.cls; }
        if (c !== null) { self.hidden[c] = !self.hidden[c]; t.classList.toggle("off", !!self.hidden[c]); }
        if (v !== null || c !== null) redraw();
      });
    }
    window.addEventListener("resize", redraw);
  };

  // report.html#only=structure-2 shows that section alone (to print or
  // screenshot one structure)
  function only() {
    var m = /^#only=([\w-]+)$/.exec(window.location.hash || "");
    if (!m || !document.getElementById(m[1])) return;
    var kids = document.body.children;
    for (var i = 0; i < kids.length; i++) {
      var t = kids[i].tagName;
      if ((t === "SECTION" || t === "HEADER") && kids[i].id !== m[1]) kids[i].style.display = "none";
    }
  }

  function init() {
    only();
    var canv = document.querySelectorAll("canvas.v3d"), ok = 0;
    for (var i = 0; i < canv.length; i++) {
      try {
        var src = document.getElementById(canv[i].getAttribute("data-src"));
        var v = new Viewer(canv[i], JSON.parse(src.textContent));
        v.draw();
        ok++;
      } catch (e) {
        report("viewer " + i + ": " + e);
      }
    }
    document.body.setAttribute("data-viewers-ready", String(ok));
  }
  if (document.readyState === "loading") document.addEventListener("DOMContentLoaded", init);
  else init();
})();
