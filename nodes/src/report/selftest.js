// What a test (or a curious reader, in the console) can check about this
// page once it has loaded: the script errors seen, how many thumbnails
// decoded and drew something other than the page background, and what
// each point-cloud viewer drew. Written as JSON into #mvsflow-selftest.
(function () {
  'use strict';
  function thumbs() {
    var imgs = document.querySelectorAll('img.thumb');
    var loaded = 0, drawn = 0;
    var canvas = document.createElement('canvas');
    var ctx = canvas.getContext('2d', { willReadFrequently: true });
    for (var i = 0; i < imgs.length; i++) {
      var img = imgs[i];
      if (!img.complete || img.naturalWidth === 0) continue;
      loaded++;
      if (!ctx) continue;
      canvas.width = img.naturalWidth;
      canvas.height = img.naturalHeight;
      ctx.fillStyle = '#ffffff';
      ctx.fillRect(0, 0, canvas.width, canvas.height);
      ctx.drawImage(img, 0, 0);
      var d = ctx.getImageData(0, 0, canvas.width, canvas.height).data;
      var other = 0;
      for (var k = 0; k < d.length; k += 4) {
        if (d[k] < 245 || d[k + 1] < 245 || d[k + 2] < 245) other++;
      }
      if (other > 0) drawn++;
    }
    return { total: imgs.length, loaded: loaded, drawn: drawn };
  }
  // Page coordinates (CSS pixels) of an element: where a screenshot of
  // the whole page shows it.
  function rect(el) {
    var r = el.getBoundingClientRect();
    return [Math.round(r.left + window.scrollX), Math.round(r.top + window.scrollY),
            Math.round(r.width), Math.round(r.height)];
  }
  function rects() {
    var out = { thumbnails: [], canvases: [] };
    var imgs = document.querySelectorAll('img.thumb');
    for (var i = 0; i < imgs.length && i < 8; i++) out.thumbnails.push(rect(imgs[i]));
    var canvases = document.querySelectorAll('.cloud-viewer canvas');
    for (var k = 0; k < canvases.length; k++) out.canvases.push(rect(canvases[k]));
    return out;
  }
  function report() {
    var out = document.getElementById('mvsflow-selftest');
    if (!out) return;
    out.textContent = JSON.stringify({
      errors: window.mvsflowErrors || [],
      thumbnails: thumbs(),
      viewers: window.mvsflowViewers || [],
      rects: rects(),
      height: document.documentElement.scrollHeight
    });
    document.body.setAttribute('data-selftest', 'done');
  }
  window.addEventListener('load', function () { setTimeout(report, 200); });
})();
