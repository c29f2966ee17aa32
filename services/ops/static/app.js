// The dashboard's few lines of script: JSON bodies and the token for htmx requests, the
// connection badge, and a record of the event ids received (the browser tests read it).
(function () {
  "use strict";
  // Form fields as the JSON bodies the API takes; `plants` is always a list.
  htmx.defineExtension("json-form", {
    onEvent: function (name, evt) {
      if (name === "htmx:configRequest") {
        evt.detail.headers["Content-Type"] = "application/json";
      }
    },
    encodeParameters: function (xhr, parameters) {
      xhr.overrideMimeType("text/json");
      var body = {};
      parameters.forEach(function (value, key) {
        if (key === "plants") {
          (body.plants = body.plants || []).push(value);
        } else {
          body[key] = value;
        }
      });
      return JSON.stringify(body);
    },
  });

  // ids: every event id received; streams: which connection (1, 2, …) each came over.
  var seen = { ids: [], streams: [], reconnects: 0, opened: 0 };
  window.leafgraspEvents = seen;

  document.addEventListener("htmx:configRequest", function (evt) {
    var token = localStorage.getItem("leafgrasp-token");
    if (token && evt.detail.verb !== "get") {
      evt.detail.headers["Authorization"] = "Bearer " + token;
    }
  });
  var TYPES = ["gantry", "state", "estop", "job", "cycle", "plan", "model", "gap"];
  document.addEventListener("htmx:sseOpen", function (evt) {
    seen.opened += 1;
    if (seen.opened > 1) seen.reconnects += 1;
    setConn("live", "ok");
    var source = evt.detail.source;
    // A native reconnect reopens the same EventSource (sending Last-Event-ID): watch it once.
    if (source && !source.leafgraspWatched) {
      source.leafgraspWatched = true;
      TYPES.forEach(function (type) {
        source.addEventListener(type, function (e) {
          var id = parseInt(e.lastEventId, 10);
          if (!isNaN(id)) { seen.ids.push(id); seen.streams.push(seen.opened); }
        });
      });
    }
  });
  document.addEventListener("htmx:sseError", function () { setConn("reconnecting…", "warn"); });
  document.addEventListener("htmx:responseError", function (evt) {
    var text = evt.detail.xhr.responseText;
    try { text = JSON.parse(text).error.message; } catch (e) { /* not an error body */ }
    setConn("refused: " + text, "warn");
  });

  function setConn(text, kind) {
    var el = document.getElementById("conn");
    if (el) { el.textContent = text; el.className = "conn " + kind; }
  }

  document.addEventListener("DOMContentLoaded", function () {
    var input = document.getElementById("token");
    input.value = localStorage.getItem("leafgrasp-token") || "";
    input.addEventListener("change", function () { localStorage.setItem("leafgrasp-token", input.value); });
  });
})();
