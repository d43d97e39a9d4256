// REST client for the backend under /api. One place that knows the token, turns every failed request
// into an ApiError carrying the backend's `detail`, and maps 422 locations to form fields.

const TOKEN_KEY = "til.token";

export function getToken() {
  return sessionStorage.getItem(TOKEN_KEY);
}

export function setToken(token) {
  if (token) sessionStorage.setItem(TOKEN_KEY, token);
  else sessionStorage.removeItem(TOKEN_KEY);
}

// Text of a FastAPI `detail`: a string, or a list of {loc, msg} (validation errors).
export function detailText(detail) {
  if (detail == null) return "";
  if (typeof detail === "string") return detail;
  if (Array.isArray(detail)) {
    return detail.map((e) => {
      const loc = (e.loc || []).filter((p) => p !== "body").join(".");
      return loc ? `${loc}: ${e.msg}` : e.msg;
    }).join("; ");
  }
  return JSON.stringify(detail);
}

export class ApiError extends Error {
  constructor(status, detail, method, path) {
    const text = detailText(detail) || (status ? `HTTP ${status}` : "request failed");
    super(`${method} ${path} → ${status || "no answer"}: ${text}`);
    this.status = status;
    this.detail = detail;
    this.text = text;
  }
  // validation errors as a list of {loc, msg}, empty for other errors
  get fieldErrors() {
    return Array.isArray(this.detail) ? this.detail : [];
  }
}

let onUnauthorized = () => {};
export function setUnauthorizedHandler(fn) {
  onUnauthorized = fn;
}

// api("/runs", {method: "POST", json: {...}}) -> parsed JSON (null for 204). Throws ApiError.
export async function api(path, { method = "GET", json, form, signal } = {}) {
  const headers = {};
  const token = getToken();
  if (token) headers.Authorization = `Bearer ${token}`;
  let body;
  if (json !== undefined) {
    headers["Content-Type"] = "application/json";
    body = JSON.stringify(json);
  } else if (form !== undefined) {
    body = form; // FormData: the browser sets the multipart boundary
  }
  let resp;
  try {
    resp = await fetch(`/api${path}`, { method, headers, body, signal });
  } catch (e) {
    if (e.name === "AbortError") throw e;
    throw new ApiError(0, `backend unreachable (${e.message})`, method, `/api${path}`);
  }
  if (resp.status === 204) return null;
  const type = resp.headers.get("content-type") || "";
  const data = type.includes("json") ? await resp.json().catch(() => null) : await resp.text();
  if (!resp.ok) {
    const detail = data && typeof data === "object" ? data.detail : data || resp.statusText;
    if (resp.status === 401 && path !== "/me") onUnauthorized();
    throw new ApiError(resp.status, detail, method, `/api${path}`);
  }
  return data;
}

// A link to one of a run's files that works without a header (a download, the rerun viewer): it carries a
// ticket the backend signs for that file (and a CSV's rate and channels), good for a few minutes, never the
// token (URLs end up in browser and shell history). {kind, rate_hz, channels} as POST /api/runs/{id}/tickets.
export async function ticketUrl(runId, ticket, absolute = false) {
  const t = await api(`/runs/${encodeURIComponent(runId)}/tickets`, { method: "POST", json: ticket });
  return absolute ? new URL(t.url, location.origin).href : t.url;
}

// Field errors of a 422 as {path: "profile.pedal", index, msg}, `path` relative to the given prefix of the
// loc (e.g. ["body", "body"] for POST /api/scenarios {"name", "body"}).
export function locatedErrors(err, prefix) {
  return err.fieldErrors.map((e) => {
    let loc = e.loc || [];
    const n = prefix.length;
    const under = loc.length >= n && prefix.every((p, i) => loc[i] === p);
    if (under) loc = loc.slice(n);
    else if (loc[0] === "body") loc = loc.slice(1); // e.g. ["body", "name"] beside ["body", "body", ...]
    return { loc, msg: e.msg, outside: !under };
  });
}

export const ROLES = ["viewer", "operator", "admin"];
export function roleAtLeast(role, needed) {
  return ROLES.indexOf(role) >= ROLES.indexOf(needed);
}
