// Numbers and times as people read them.

const locale = undefined;  // the browser's
const integer = new Intl.NumberFormat(locale, { maximumFractionDigits: 0 });
const fixed = new Map();

export function fmtInt(n) {
  return n === null || n === undefined || Number.isNaN(n) ? "\u2013" : integer.format(n);
}

export function fmtNum(n, digits = 1) {
  if (n === null || n === undefined || !Number.isFinite(n)) return "\u2013";
  if (!fixed.has(digits)) {
    fixed.set(digits, new Intl.NumberFormat(locale, { minimumFractionDigits: digits, maximumFractionDigits: digits }));
  }
  return fixed.get(digits).format(n);
}

export function fmtSigned(n, digits = 1) {
  if (n === null || n === undefined || !Number.isFinite(n)) return "\u2013";
  return (n > 0 ? "+" : "") + fmtNum(n, digits);
}

export function fmtProb(p) {
  return fmtNum(p, 3);
}

export function fmtPercent(p) {
  return `${fmtNum(p * 100, 0)}%`;
}

export function fmtDuration(seconds) {
  if (seconds === null || seconds === undefined || !Number.isFinite(seconds)) return "\u2013";
  if (seconds < 1) return `${fmtNum(seconds, 2)} s`;
  if (seconds < 60) return `${fmtNum(seconds, 1)} s`;
  const m = Math.floor(seconds / 60);
  const s = Math.round(seconds % 60);
  if (m < 60) return `${m} min ${s} s`;
  return `${Math.floor(m / 60)} h ${m % 60} min`;
}

export function fmtTime(iso) {
  if (!iso) return "\u2013";
  const t = new Date(iso);
  if (Number.isNaN(t.getTime())) return iso;
  const ago = (Date.now() - t.getTime()) / 1000;
  if (ago >= 0 && ago < 60) return `${Math.max(0, Math.round(ago))} s ago`;
  if (ago >= 0 && ago < 3600) return `${Math.round(ago / 60)} min ago`;
  return t.toLocaleString(locale, { dateStyle: "short", timeStyle: "short" });
}

/** The first block of a UUID: enough to tell ids apart on screen; the full id is in the title. */
export function shortId(id) {
  return id ? String(id).split("-")[0] : "\u2013";
}
