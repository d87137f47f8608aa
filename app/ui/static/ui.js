// The barkid page: every call goes to the public /v1 API with the key in X-API-Key.
// The key is kept in sessionStorage (this tab only); its role (GET /v1/keys/me) decides what is shown.
"use strict";

const KEY_STORE = "barkid.key";
const ROLES = ["lookup", "identify", "enroll", "admin"];
const VIEWS = ["key", "identify", "trees", "tree", "enroll", "job"];
const NEEDS = {identify: "identify", trees: "lookup", tree: "lookup", enroll: "enroll", job: "enroll"};
let me = null;          // {id, role, label} of the key
let jobTimer = null;    // the job page's poll
const objectUrls = [];  // thumbnails of the current view, released on the next

const $ = (id) => document.getElementById(id);

function el(tag, attrs = {}, ...children) {
  const node = document.createElement(tag);
  for (const [name, value] of Object.entries(attrs)) {
    if (name === "class") node.className = value;
    else if (name === "style") node.style.cssText = value;  // CSSOM: allowed under the CSP, a style attribute is not
    else if (name.startsWith("data-") || name === "href" || name === "role" || name.startsWith("aria-")) node.setAttribute(name, value);
    else node[name] = value;
  }
  for (const child of children) if (child !== null && child !== undefined) node.append(child);
  return node;
}

function roleAtLeast(role) {
  return me !== null && ROLES.indexOf(me.role) >= ROLES.indexOf(role);
}

function say(text, kind = "error") {
  const box = $("message");
  box.textContent = text;
  box.className = kind;
  box.hidden = !text;
}

class ApiError extends Error {
  constructor(status, problem) {
    super(problem && (problem.detail || problem.title) || `HTTP ${status}`);
    this.status = status;
    this.problem = problem;
  }
}

async function api(path, options = {}) {
  const headers = new Headers(options.headers || {});
  headers.set("X-API-Key", sessionStorage.getItem(KEY_STORE) || "");
  if (options.method === "POST") headers.set("Idempotency-Key", crypto.randomUUID ? crypto.randomUUID() : String(Date.now()) + Math.random());
  const answer = await fetch(path, {...options, headers});
  if (!answer.ok) {
    let problem = null;
    try { problem = await answer.json(); } catch (_) { /* not a problem document */ }
    throw new ApiError(answer.status, problem);
  }
  return answer;
}

const getJson = async (path) => (await api(path)).json();
const postForm = async (path, form) => (await api(path, {method: "POST", body: form})).json();

// ---- key ----------------------------------------------------------------------------------
async function loadKey() {
  if (!sessionStorage.getItem(KEY_STORE)) { me = null; return; }
  try {
    me = await getJson("/v1/keys/me");
  } catch (err) {
    me = null;
    if (err.status === 401) sessionStorage.removeItem(KEY_STORE);
    say(`The key was refused: ${err.message}`);
  }
}

function showKey() {
  $("nav").hidden = me === null;
  $("who").hidden = me === null;
  if (me === null) return;
  $("who-text").textContent = `key ${me.id} · ${me.role}${me.label ? " · " + me.label : ""}`;
  for (const link of $("nav").querySelectorAll("a[data-role]")) link.hidden = !roleAtLeast(link.dataset.role);
}

$("key-form").addEventListener("submit", async (event) => {
  event.preventDefault();
  sessionStorage.setItem(KEY_STORE, $("key-input").value.trim());
  $("key-input").value = "";
  say("");
  await loadKey();
  showKey();
  if (me !== null) { if (!location.hash || location.hash === "#key") location.hash = "#identify"; else route(); }
});

$("forget-key").addEventListener("click", () => {
  sessionStorage.removeItem(KEY_STORE);
  me = null;
  showKey();
  route();
});

// ---- views --------------------------------------------------------------------------------
function show(view) {
  for (const name of VIEWS) $("view-" + name).hidden = name !== view;
  for (const link of $("nav").querySelectorAll("a")) link.classList.toggle("active", link.getAttribute("href") === "#" + view);
}

function route() {
  clearTimeout(jobTimer);
  while (objectUrls.length) URL.revokeObjectURL(objectUrls.pop());
  say("");
  if (me === null) { show("key"); return; }
  const [view, id] = (location.hash.slice(1) || (roleAtLeast("identify") ? "identify" : "trees")).split("/");
  const name = VIEWS.includes(view) && view !== "key" ? view : "identify";
  const allowed = roleAtLeast(NEEDS[name]);
  show(allowed || name === "enroll" ? name : null);
  if (name === "enroll") {
    $("enroll-refused").hidden = allowed;
    $("enroll-forms").hidden = !allowed;
    $("job-list").replaceChildren();
    if (allowed) loadJobs();
    return;
  }
  if (!allowed) { say(`This key (${me.role}) may not open this page: it needs role ${NEEDS[name]} or higher.`); return; }
  if (name === "trees") searchTrees();
  else if (name === "tree") loadTree(id);
  else if (name === "job") watchJob(id);
}

window.addEventListener("hashchange", route);

// ---- identify -----------------------------------------------------------------------------
function position() {
  return new Promise((resolve) => {
    if (!navigator.geolocation) { resolve(null); return; }
    navigator.geolocation.getCurrentPosition((p) => resolve(p.coords), () => resolve(null), {timeout: 10000, maximumAge: 60000});
  });
}

function scoreBar(score, threshold, scale) {
  const bar = el("div", {class: "bar", role: "img", "aria-label": `score ${score}, threshold ${threshold}`});
  bar.append(el("span", {class: score >= threshold ? "fill pass" : "fill", style: `width:${Math.min(100, 100 * score / scale)}%`}));
  bar.append(el("i", {class: "threshold", style: `left:${Math.min(100, 100 * threshold / scale)}%`, title: `threshold ${threshold}`}));
  return bar;
}

function verdict(result) {
  if (result.novel) return el("p", {class: "verdict novel"}, "Novel surface: no enrolled tree reaches the threshold.");
  if (result.ambiguous) return el("p", {class: "verdict ambiguous"},
    `Ambiguous: the two best trees are ${result.margin} matches apart (at least ${result.min_margin} needed). Neither is the answer.`);
  const best = result.candidates[0];
  return el("p", {class: "verdict match"}, "This is ", el("a", {href: `#tree/${best.tree_id}`}, best.external_ref), ".");
}

$("identify-form").addEventListener("submit", async (event) => {
  event.preventDefault();
  const out = $("identify-result");
  const file = $("identify-photo").files[0];
  if (!file) return;
  const form = new FormData();
  form.append("photo", file);
  const second = $("identify-second").open ? $("identify-photo-2").files[0] : null;
  if (second) form.append("photo", second);  // two photos of one surface: one answer
  const button = event.submitter || event.target.querySelector("button");
  button.disabled = true;
  out.replaceChildren(el("p", {class: "busy"}, "Identifying…"));
  try {
    if ($("identify-geo").checked) {
      const where = await position();
      if (where) { form.append("lat", where.latitude.toFixed(6)); form.append("lon", where.longitude.toFixed(6)); }
    }
    const result = await postForm("/v1/identify", form);
    const scale = Math.max(result.threshold * 2, ...result.candidates.map((c) => c.score), 1);
    const list = el("ol", {class: "candidates"});
    for (const c of result.candidates) {
      list.append(el("li", {class: "candidate", "data-tree": c.external_ref},
        el("div", {class: "row"}, el("a", {href: `#tree/${c.tree_id}`}, c.external_ref),
           el("span", {class: "muted"}, ` ${c.surface_label}`), el("b", {class: "score"}, `${c.score}`)),
        scoreBar(c.score, result.threshold, scale)));
    }
    const drawings = [];
    if (result.identification_id) {
      for (const c of result.candidates.slice(0, 2)) {
        const figure = el("figure", {class: "matches", "data-image": String(c.image_id)},
          el("figcaption", {}, `Your photo (left) and ${c.external_ref} · ${c.surface_label} (right): ${c.verified_matches} verified matches`));
        figure.prepend(await blobImage(`/v1/identifications/${result.identification_id}/matches/${c.image_id}.png`,
                                       `matches with ${c.external_ref}`));
        drawings.push(figure);
      }
    }
    out.replaceChildren(verdict(result),
      el("p", {class: "muted"}, `Threshold ${result.threshold} verified matches (${result.threshold_source}); ` +
         `${result.searched} photos verified in ${Math.round(result.timings_ms.total)} ms.`),
      result.candidates.length ? list : el("p", {}, "No candidate tree."), ...drawings);
  } catch (err) {
    out.replaceChildren();
    if (err.problem && err.problem.advice) {  // the photo cannot be identified as taken: say how to retake it
      const which = second ? (err.problem.photo === 1 ? "The second photo" : "The first photo") : "The photo";
      out.replaceChildren(el("div", {class: "retake", role: "alert"},
        el("p", {class: "verdict retake"}, `${which} ${err.problem.title.replace(/^The photo /, "")}.`),
        el("p", {class: "advice"}, err.problem.advice),
        el("p", {class: "muted"}, err.problem.detail)));
    } else {
      say(`Identify failed: ${err.message}`);
    }
  } finally {
    button.disabled = false;
  }
});

// ---- trees --------------------------------------------------------------------------------
let treeCursor = null;

async function searchTrees(cursor = null) {
  const params = new URLSearchParams({limit: "50"});
  const query = $("tree-query").value.trim();
  if (query) params.set($("tree-field").value, query);
  if (cursor) params.set("cursor", cursor);
  try {
    const page = await getJson(`/v1/trees?${params}`);
    if (!cursor) $("tree-list").replaceChildren();
    for (const t of page.trees) {
      $("tree-list").append(el("li", {},
        el("a", {href: `#tree/${t.id}`, class: "row"}, el("b", {}, t.external_ref),
           el("span", {class: "muted"}, ` ${t.species || ""} · ${t.surface_count} surfaces · ${t.image_count} photos`))));
    }
    $("tree-total").textContent = `${page.total} tree${page.total === 1 ? "" : "s"}`;
    treeCursor = page.next_cursor;
    $("tree-more").hidden = !treeCursor;
  } catch (err) {
    say(`Could not list trees: ${err.message}`);
  }
}

$("tree-search").addEventListener("submit", (event) => { event.preventDefault(); searchTrees(); });
$("tree-more").addEventListener("click", () => searchTrees(treeCursor));

async function blobImage(path, name, className = "drawing") {
  // /v1 routes need the key header, so images are fetched and shown from a blob (scaled by CSS).
  const img = el("img", {class: className, alt: name});
  try {
    const blob = await (await api(path)).blob();
    const url = URL.createObjectURL(blob);
    objectUrls.push(url);
    img.src = url;
  } catch (err) {
    img.alt = `${name} (${err.message})`;
  }
  return img;
}

async function loadTree(id) {
  $("tree-title").textContent = "Tree";
  $("tree-facts").textContent = "";
  $("tree-surfaces").replaceChildren();
  $("tree-sightings").replaceChildren();
  $("sightings-more").hidden = true;
  try {
    const tree = await getJson(`/v1/trees/${encodeURIComponent(id)}`);
    loadSightings(tree.id);
    $("tree-title").textContent = tree.external_ref;
    const where = tree.latitude === null ? "no location" : `${tree.latitude.toFixed(5)}, ${tree.longitude.toFixed(5)}`;
    $("tree-facts").textContent = `${tree.species || "species not given"} · ${where} · ${tree.surface_count} surfaces · ${tree.image_count} photos`;
    for (const s of tree.surfaces) {
      const block = el("div", {class: "surface card", "data-surface": s.label},
        el("h2", {}, s.label), el("p", {class: "muted"}, `${s.image_count} photos`));
      const strip = el("div", {class: "thumbs"});
      block.append(strip);
      $("tree-surfaces").append(block);
      const page = await getJson(`/v1/surfaces/${s.id}/images?limit=12`);
      for (const image of page.images) {
        // A 256 px thumbnail in the strip; the photo as enrolled on a tap.
        const thumb = await blobImage(`/v1/images/${image.id}/photo?max_side=256`, image.file_name, "thumb");
        thumb.dataset.image = String(image.id);
        thumb.addEventListener("click", () => showLarge(`/v1/images/${image.id}/photo`, image.file_name || `photo ${image.id}`));
        strip.append(thumb);
      }
    }
    if (!tree.surfaces.length) $("tree-surfaces").append(el("p", {}, "No surface enrolled yet."));
  } catch (err) {
    say(`Could not open the tree: ${err.message}`);
  }
}

// ---- enroll -------------------------------------------------------------------------------
async function showLarge(path, caption) {
  // The full photo or a match drawing in a dialog, fetched with the key like every /v1 image.
  const dialog = $("photo-dialog");
  $("photo-caption").textContent = caption;
  $("photo-full").replaceWith(Object.assign(await blobImage(path, caption, "full"), {id: "photo-full"}));
  if (!dialog.open) dialog.showModal();
}

let sightingsCursor = null;
let sightingsTree = null;

function sightingText(s) {
  if (s.answer) return "named this tree";
  if (s.ambiguous) return "ambiguous: this tree and another one were too close";
  return "a candidate, not the answer";
}

async function loadSightings(treeId, cursor = null) {
  sightingsTree = treeId;
  const params = new URLSearchParams({limit: "20"});
  if (cursor) params.set("cursor", cursor);
  try {
    const page = await getJson(`/v1/trees/${treeId}/identifications?${params}`);
    if (sightingsTree !== treeId) return;  // another tree was opened meanwhile
    for (const s of page.sightings) {
      const when = new Date(s.time).toLocaleString();
      const item = el("li", {class: "sighting", "data-identification": String(s.identification_id),
                             "data-answer": String(s.answer), "data-ambiguous": String(s.ambiguous)},
        el("div", {class: "row"}, el("span", {}, when), el("span", {class: "muted"}, ` ${sightingText(s)}`),
           el("b", {class: "score"}, `${s.score}`)));
      if (s.photo_kept) {
        const link = el("button", {type: "button", class: "drawing-link"}, "Show the matches");
        link.addEventListener("click", () => showLarge(
          `/v1/identifications/${s.identification_id}/matches/${s.image_id}.png`,
          `Identification ${s.identification_id}: the query photo (left) and this tree's photo (right)`));
        item.append(link);
      }
      $("tree-sightings").append(item);
    }
    sightingsCursor = page.next_cursor;
    $("sightings-more").hidden = !sightingsCursor;
    if (!cursor && !page.sightings.length && !sightingsCursor)
      $("tree-sightings").append(el("li", {class: "row muted"}, "No sighting yet."));
  } catch (err) {
    say(`Could not list the sightings: ${err.message}`);
  }
}

$("sightings-more").addEventListener("click", () => loadSightings(sightingsTree, sightingsCursor));

async function treeByRef(ref) {
  const page = await getJson(`/v1/trees?${new URLSearchParams({external_ref: ref, limit: "1"})}`);
  if (!page.trees.length) throw new Error(`no tree with reference ${ref}: create it first`);
  return page.trees[0];
}

function busy(form, on) { for (const b of form.querySelectorAll("button")) b.disabled = on; }

$("tree-form").addEventListener("submit", async (event) => {
  event.preventDefault();
  const form = event.target;
  const body = {external_ref: form.external_ref.value.trim()};
  if (form.species.value.trim()) body.species = form.species.value.trim();
  busy(form, true);
  try {
    if (form.here.checked) {
      const where = await position();
      if (where) { body.latitude = where.latitude; body.longitude = where.longitude; }
    }
    const tree = await (await api("/v1/trees", {method: "POST", body: JSON.stringify(body),
                                                headers: {"Content-Type": "application/json"}})).json();
    form.reset();
    location.hash = `#tree/${tree.id}`;
  } catch (err) {
    say(`Could not create the tree: ${err.message}`);
  } finally {
    busy(form, false);
  }
});

$("surface-form").addEventListener("submit", async (event) => {
  event.preventDefault();
  const form = event.target;
  busy(form, true);
  say("Enrolling the photos…", "info");
  try {
    const tree = await treeByRef(form.tree.value.trim());
    const body = new FormData();
    for (const file of form.photos.files) body.append("photos", file);
    if (form.label.value.trim()) body.append("label", form.label.value.trim());
    await postForm(`/v1/trees/${tree.id}/surfaces`, body);
    form.reset();
    location.hash = `#tree/${tree.id}`;
  } catch (err) {
    say(`Could not add the surface: ${err.message}`);
  } finally {
    busy(form, false);
  }
});

$("bulk-form").addEventListener("submit", async (event) => {
  event.preventDefault();
  const form = event.target;
  busy(form, true);
  try {
    const body = new FormData();
    body.append("archive", form.archive.files[0]);
    const job = await postForm("/v1/enrollments", body);
    form.reset();
    location.hash = `#job/${job.id}`;
  } catch (err) {
    say(`Could not start the job: ${err.message}`);
  } finally {
    busy(form, false);
  }
});

async function loadJobs() {
  try {
    const page = await getJson("/v1/enrollments?limit=10");
    for (const job of page.jobs) {
      $("job-list").append(el("li", {}, el("a", {href: `#job/${job.id}`, class: "row"}, el("b", {}, `Job ${job.id}`),
        el("span", {class: "muted"}, ` ${job.status} · ${job.done}/${job.total} done · ${job.failed} failed`))));
    }
  } catch (err) {
    say(`Could not list the jobs: ${err.message}`);
  }
}

const ENDED = ["done", "failed", "cancelled"];

async function watchJob(id) {
  try {
    const job = await getJson(`/v1/enrollments/${encodeURIComponent(id)}`);
    if (location.hash !== `#job/${id}`) return;
    $("job-title").textContent = `Job ${job.id}`;
    const status = $("job-status");
    status.textContent = job.status + (job.error ? `: ${job.error}` : "");
    status.dataset.status = job.status;
    $("job-progress").value = job.progress;
    $("job-counts").textContent = `${job.done} done · ${job.failed} failed · ${job.cancelled} cancelled · ${job.pending} pending of ${job.total}`;
    $("job-failed").replaceChildren(...job.items.filter((i) => i.status === "failed").map((i) =>
      el("li", {class: "failed-item"}, el("b", {}, i.file_name), el("span", {}, ` ${i.error || "failed"}`))));
    if (!job.items.some((i) => i.status === "failed")) $("job-failed").append(el("li", {class: "muted"}, "None."));
    if (!ENDED.includes(job.status)) jobTimer = setTimeout(() => watchJob(id), 1000);
  } catch (err) {
    say(`Could not read the job: ${err.message}`);
  }
}

// ---- start --------------------------------------------------------------------------------
(async () => {
  await loadKey();
  showKey();
  route();
})();
