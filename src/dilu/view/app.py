"""The web app of `dilu view`: server-rendered pages over a `ServedFolder`, on Starlette.

Every page is plain HTML from a Jinja2 template: no script, no build step, and every form
works with a browser's own submit. Blocking work (reading records, replaying episodes,
saving stores) runs in Starlette's thread pool.
"""

from __future__ import annotations

import getpass
import html
from collections.abc import Awaitable, Callable, Mapping
from dataclasses import dataclass, field
from typing import Any
from urllib.parse import quote, urlencode, urlsplit

from dilu.errors import ConfigError, MemoryStoreError, MissingDependencyError
from dilu.types import DecisionPath, Experience, Recall
from dilu.view.charts import OUTCOME_COLOURS, CurvePoint, learning_curve_svg
from dilu.view.folder import (
    EpisodeEntry,
    EpisodeView,
    OutsideFolderError,
    ServedFolder,
    TimelineRow,
)
from dilu.view.replay import Replay, ReplayCache, replay_episode
from dilu.view.review import StagedReview
from dilu.view.stores import (
    EditConflict,
    EditRejected,
    MemoryEdit,
    MemoryFilter,
    StoreHandle,
    available_actions,
    etag,
)

try:
    import jinja2
    from starlette.applications import Starlette
    from starlette.concurrency import run_in_threadpool
    from starlette.requests import Request
    from starlette.responses import FileResponse, HTMLResponse, RedirectResponse, Response
    from starlette.routing import Route
    from starlette.types import ASGIApp, Receive, Scope, Send
except ImportError as exc:  # pragma: no cover - exercised only without the extra
    raise MissingDependencyError(
        exc.name or "starlette", "view", "The browser view (dilu view)"
    ) from exc

__all__ = ["ViewState", "create_app"]

LIST_LIMIT = 200
"""Most rows a memory list shows; a narrower filter shows the rest."""

SORT_KEYS = ("agent", "setting", "seed", "outcome", "success_steps", "decisions")


@dataclass
class ViewState:
    """What the app serves and remembers between requests.

    Attributes:
        folder: the served folder.
        reviewer: the name written into the provenance of reviewed and edited memories.
        handles: the memory stores, by name.
        review: the staged review, for a staged learning run.
        replays: replayed episodes, by episode.
    """

    folder: ServedFolder
    reviewer: str
    handles: dict[str, StoreHandle] = field(default_factory=dict)
    review: StagedReview | None = None
    replays: ReplayCache = field(default_factory=ReplayCache)

    @classmethod
    def of(cls, folder: ServedFolder, reviewer: str | None = None) -> ViewState:
        """The state for ``folder``, its stores opened on first use."""
        handles = {name: StoreHandle(ref) for name, ref in folder.stores.items()}
        review = None
        if "staged" in handles and "memory" in handles:
            review = StagedReview(folder.root, handles["staged"], handles["memory"])
        return cls(folder, reviewer or _user(), handles, review)


def _user() -> str:
    try:
        return getpass.getuser()
    except (KeyError, OSError):  # no name for this uid (a bare container)
        return "reviewer"


# ---------------------------------------------------------------- templates


def _environment() -> jinja2.Environment:
    env = jinja2.Environment(
        loader=jinja2.PackageLoader("dilu.view", "templates"),
        autoescape=jinja2.select_autoescape(["html"]),
        undefined=jinja2.StrictUndefined,
        trim_blocks=True,
        lstrip_blocks=True,
    )
    env.filters["q"] = lambda value: quote(str(value), safe="")
    env.filters["path_label"] = _path_label
    env.filters["first_line"] = _first_line
    env.filters["last_line"] = _last_line
    env.globals["qs"] = _qs
    env.globals["outcome_colours"] = OUTCOME_COLOURS
    return env


def _qs(**params: Any) -> str:
    kept = {k: v for k, v in params.items() if v not in (None, "")}
    return "?" + urlencode(kept) if kept else ""


def _path_label(path: DecisionPath) -> str:
    return {DecisionPath.LLM: "LLM", DecisionPath.MEMORY: "fast path", DecisionPath.RULE: "rule"}[
        path
    ]


def _first_line(text: str) -> str:
    lines = [ln for ln in text.strip().splitlines() if ln.strip()]
    return lines[0] if lines else ""


def _last_line(text: str) -> str:
    lines = [ln for ln in text.strip().splitlines() if ln.strip()]
    return lines[-1] if lines else ""


class _Pages:
    def __init__(self, state: ViewState) -> None:
        self.state = state
        self.env = _environment()

    def render(
        self, request: Request, name: str, status: int = 200, **context: Any
    ) -> HTMLResponse:
        folder = self.state.folder
        base = {
            "request_path": request.url.path,
            "folder": folder,
            "reviewer": self.state.reviewer,
            "stores": self.state.handles,
            "has_review": self.state.review is not None,
            "has_runs": folder.kind != "store",
            "has_learning": folder.kind == "learn",
            "notice": request.query_params.get("notice", ""),
        }
        text = self.env.get_template(name).render(**base, **context)
        return HTMLResponse(text, status_code=status)

    def problem(self, request: Request, status: int, title: str, message: str) -> HTMLResponse:
        return self.render(request, "problem.html", status=status, title=title, message=message)


# ------------------------------------------------------------------- pages


def _sorted_entries(entries: list[EpisodeEntry], params: Mapping[str, str]) -> list[EpisodeEntry]:
    shown = [
        e
        for e in entries
        if (not params.get("agent") or e.agent == params["agent"])
        and (not params.get("setting") or e.setting == params["setting"])
        and (not params.get("outcome") or e.outcome == params["outcome"])
        and (not params.get("seed") or str(e.seed) == params["seed"].strip())
    ]
    key = params.get("sort", "")
    if key in SORT_KEYS:
        shown.sort(
            key=lambda e: (getattr(e, key) is None, getattr(e, key)),
            reverse=params.get("order") == "desc",
        )
    return shown


@dataclass(frozen=True)
class _Side:
    """One agent's column of the side-by-side page."""

    view: EpisodeView
    rows: list[TimelineRow]
    replay: Replay


class _Handlers:
    def __init__(self, state: ViewState) -> None:
        self.state = state
        self.pages = _Pages(state)

    # ------------------------------------------------------------ runs

    def home(self, request: Request) -> Response:
        target = "/memory" if self.state.folder.kind == "store" else "/runs"
        return RedirectResponse(target, status_code=303)

    def runs(self, request: Request) -> Response:
        folder = self.state.folder
        if folder.kind == "store":
            return self.pages.problem(
                request,
                404,
                "No runs here",
                "The served folder is a memory store; it holds no episodes.",
            )
        entries = folder.episodes()
        params = dict(request.query_params)
        shown = _sorted_entries(entries, params)
        agents = sorted({e.agent for e in entries})
        pairs: dict[tuple[str, int | None], list[str]] = {}
        for e in entries:
            pairs.setdefault((e.setting, e.seed), []).append(e.agent)
        comparable = sorted(
            (k for k, v in pairs.items() if len(set(v)) > 1), key=lambda k: (k[0], k[1] or 0)
        )
        return self.pages.render(
            request,
            "runs.html",
            entries=shown,
            total=len(entries),
            params=params,
            agents=agents,
            settings=sorted({e.setting for e in entries}),
            outcomes=sorted({e.outcome for e in entries}),
            sort_keys=SORT_KEYS,
            comparable=comparable[:50],
        )

    def _episode(self, request: Request) -> EpisodeView | None:
        try:
            return self.state.folder.episode(request.path_params["ref"])
        except KeyError:
            return None

    def episode(self, request: Request) -> Response:
        view = self._episode(request)
        if view is None:
            return self.pages.problem(
                request,
                404,
                "No such episode",
                f"The served folder has no episode {request.path_params['ref']!r}.",
            )
        others = [
            e
            for e in self.state.folder.episodes()
            if e.setting == view.entry.setting
            and e.seed == view.entry.seed
            and e.agent != view.entry.agent
        ]
        return self.pages.render(
            request, "episode.html", view=view, rows=view.rows(), others=others
        )

    def _replay(self, view: EpisodeView) -> Replay:
        entry = view.entry

        def make() -> Replay:
            setting = view.setting or self.state.folder.setting(entry.setting)
            if entry.seed is None:
                raise ConfigError("the episode has no seed, so it cannot be replayed")
            return replay_episode(
                setting,
                entry.seed,
                view.actions,
                steps=view.steps,
                speeds=view.speeds,
                lanes=view.lanes,
                crashed=None if entry.outcome == "unfinished" else entry.outcome == "collision",
            )

        return self.state.replays.get(entry.ref, make)

    def decision(self, request: Request) -> Response:
        view = self._episode(request)
        if view is None:
            return self.pages.problem(
                request, 404, "No such episode", "The served folder has no such episode."
            )
        try:
            index = int(request.path_params["step"])
        except ValueError:
            index = -1
        rows = view.rows()
        if not 0 <= index < len(rows):
            return self.pages.problem(
                request,
                404,
                "No such decision",
                f"Episode {view.entry.ref} has decisions 0 to {len(rows) - 1}.",
            )
        replay = self._replay(view)
        step = view.steps[index] if index < len(view.steps) else None
        recalled: list[tuple[str, float | None, Experience | None]] = []
        store_name = view.entry.store
        handle = self.state.handles.get(store_name) if store_name else None
        if step is not None:
            scores = list(step.decision.recalled_scores)
            for i, exp_id in enumerate(step.decision.recalled_ids):
                found = handle.get(exp_id) if handle is not None else None
                recalled.append((exp_id, scores[i] if i < len(scores) else None, found))
        return self.pages.render(
            request,
            "decision.html",
            view=view,
            row=rows[index],
            step=step,
            index=index,
            count=len(rows),
            replay=replay,
            recalled=recalled,
            store_name=store_name if handle is not None else None,
        )

    def frame(self, request: Request) -> Response:
        view = self._episode(request)
        if view is None:
            return Response("no such episode", status_code=404, media_type="text/plain")
        replay = self._replay(view)
        index = int(request.path_params["step"])
        if not 0 <= index < len(replay.frames):
            return Response(
                f"no frame {index}: {replay.check.detail}", status_code=404, media_type="text/plain"
            )
        return Response(
            replay.frames[index], media_type="image/png", headers={"Cache-Control": "max-age=3600"}
        )

    def compare(self, request: Request) -> Response:
        params = request.query_params
        entries = self.state.folder.episodes()
        setting = params.get("setting", "")
        seed = params.get("seed", "")
        same = [e for e in entries if e.setting == setting and str(e.seed) == seed]
        agents = sorted({e.agent for e in same})
        chosen = [
            params.get("a") or (agents[0] if agents else ""),
            params.get("b") or (agents[1] if len(agents) > 1 else ""),
        ]
        try:
            step = max(0, int(params.get("step", "0")))
        except ValueError:
            step = 0
        sides: list[_Side | None] = []
        for agent in chosen:
            entry = next((e for e in same if e.agent == agent), None)
            if entry is None:
                sides.append(None)
                continue
            view = self.state.folder.episode(entry.ref)
            replay = self._replay(view)
            sides.append(_Side(view, view.rows(), replay))
        longest = max([len(s.rows) for s in sides if s] + [1])
        return self.pages.render(
            request,
            "compare.html",
            setting=setting,
            seed=seed,
            agents=agents,
            chosen=chosen,
            columns=list(zip(chosen, sides, strict=True)),
            step=min(step, longest),
            longest=longest,
            choices=sorted({(e.setting, e.seed) for e in entries}, key=lambda k: (k[0], k[1] or 0)),
        )

    # ---------------------------------------------------------- memories

    def _handle(self, name: str | None) -> StoreHandle | None:
        if not self.state.handles:
            return None
        if name is None or name == "":
            return next(iter(self.state.handles.values()))
        return self.state.handles.get(name)

    def memories(self, request: Request) -> Response:
        params = dict(request.query_params)
        handle = self._handle(params.get("store"))
        if handle is None:
            message = (
                f"There is no store named {params.get('store')!r} here."
                if self.state.handles
                else "The served folder names no memory store that could be found; pass one with "
                "'dilu view PATH --memory STORE'."
            )
            return self.pages.problem(request, 404, "No memory store", message)
        handle.refresh()
        where = MemoryFilter(
            text=params.get("q", "") if params.get("match") != "similar" else "",
            kind=params.get("kind", ""),
            action=params.get("action", ""),
            source=params.get("source", ""),
            reviewed=params.get("reviewed", ""),
        )
        scored: list[Recall] | None = None
        headline = ""
        like = params.get("like", "")
        problem = ""
        if like:
            ref, _, step_text = like.rpartition("/")
            try:
                view = self.state.folder.episode(ref)
                step = view.steps[int(step_text)]
            except (KeyError, ValueError, IndexError):
                return self.pages.problem(
                    request, 404, "No such decision", f"{like!r} names no recorded decision."
                )
            scenario = step.decision.scenario
            key = scenario.key if scenario is not None else ""
            scored = handle.search(key, 50, scene=step.scene)
            headline = f"Memories whose scenes are most like decision {step.step} of episode {ref}"
        elif params.get("match") == "similar" and params.get("q", "").strip():
            if handle.searches_text():
                scored = handle.search(params["q"], 50)
                headline = f"Memories most similar to {params['q']!r}"
            else:
                problem = (
                    f"This store recalls by scene ({handle.store.embedder.embedder_id}), so a text "
                    "cannot be embedded; the list shows the memories that contain all the words "
                    "instead."
                )
                where = MemoryFilter(
                    params["q"], where.kind, where.action, where.source, where.reviewed
                )
        hits: list[tuple[Experience, float | None]]
        if scored is not None:
            hits = [(r.experience, r.score) for r in scored if where.matches(r.experience)]
            total = len(hits)
        else:
            found, total = handle.find(where, LIST_LIMIT)
            hits = [(e, None) for e in found]
        return self.pages.render(
            request,
            "memories.html",
            handle=handle,
            params=params,
            hits=hits,
            total=total,
            limit=LIST_LIMIT,
            values=handle.values(),
            headline=headline,
            problem=problem,
            size=len(handle.store),
        )

    def _memory_page(
        self,
        request: Request,
        handle: StoreHandle,
        experience: Experience | None,
        *,
        status: int = 200,
        form: MemoryEdit | None = None,
        errors: Mapping[str, str] | None = None,
        conflict: str = "",
        experience_id: str = "",
    ) -> HTMLResponse:
        if experience is None:
            return self.pages.render(
                request,
                "problem.html",
                status=404 if not conflict else status,
                title="No such memory",
                message=conflict or f"The store {handle.name} holds no memory {experience_id!r}.",
            )
        return self.pages.render(
            request,
            "memory.html",
            status=status,
            handle=handle,
            e=experience,
            etag=etag(experience),
            generation=handle.generation,
            form=form or MemoryEdit.of(experience),
            errors=errors or {},
            conflict=conflict,
            available=available_actions(experience),
            saved=request.query_params.get("saved") == "1",
        )

    def memory(self, request: Request) -> Response:
        handle = self._handle(request.path_params["store"])
        if handle is None:
            return self.pages.problem(
                request, 404, "No memory store", "There is no such store here."
            )
        handle.refresh()
        exp_id = request.path_params["id"]
        return self._memory_page(request, handle, handle.get(exp_id), experience_id=exp_id)

    def edit_memory(self, request: Request, form: Mapping[str, str]) -> Response:
        handle = self._handle(request.path_params["store"])
        if handle is None:
            return self.pages.problem(
                request, 404, "No memory store", "There is no such store here."
            )
        exp_id = request.path_params["id"]
        edit = MemoryEdit(form.get("reasoning", ""), form.get("action", ""), form.get("lesson", ""))
        try:
            handle.update(exp_id, edit, seen=form.get("etag", ""), reviewer=self.state.reviewer)
        except EditRejected as exc:
            return self._memory_page(
                request, handle, handle.get(exp_id), status=422, form=edit, errors=exc.errors
            )
        except EditConflict as exc:
            return self._memory_page(
                request,
                handle,
                exc.current,
                status=409,
                form=edit,
                conflict=str(exc),
                experience_id=exp_id,
            )
        except MemoryStoreError as exc:
            return self._memory_page(
                request,
                handle,
                handle.get(exp_id),
                status=500,
                form=edit,
                conflict=f"saving failed: {exc}",
            )
        return RedirectResponse(
            f"/memory/{quote(handle.name)}/{quote(exp_id)}?saved=1", status_code=303
        )

    def delete_memory(self, request: Request, form: Mapping[str, str]) -> Response:
        handle = self._handle(request.path_params["store"])
        if handle is None:
            return self.pages.problem(
                request, 404, "No memory store", "There is no such store here."
            )
        exp_id = request.path_params["id"]
        try:
            handle.delete(exp_id, seen=form.get("etag", ""))
        except EditConflict as exc:
            return self._memory_page(
                request, handle, exc.current, status=409, conflict=str(exc), experience_id=exp_id
            )
        except MemoryStoreError as exc:
            return self._memory_page(
                request, handle, handle.get(exp_id), status=500, conflict=f"saving failed: {exc}"
            )
        notice = f"Deleted memory {exp_id}."
        return RedirectResponse(f"/memory{_qs(store=handle.name, notice=notice)}", status_code=303)

    # ------------------------------------------------------------ review

    def review(
        self,
        request: Request,
        *,
        status: int = 200,
        failed: str = "",
        errors: Mapping[str, str] | None = None,
        form: MemoryEdit | None = None,
        message: str = "",
    ) -> Response:
        review = self.state.review
        if review is None:
            return self.pages.problem(
                request,
                404,
                "Nothing to review",
                "Only a 'dilu learn --mode staged' output folder has staged memories to review; "
                "serve that folder to review them.",
            )
        items = review.pending()
        decided = [v for _, v in items if v is not None]
        return self.pages.render(
            request,
            "review.html",
            status=status,
            items=[
                {
                    "e": e,
                    "verdict": v,
                    "etag": etag(e),
                    "form": form
                    if failed == e.id and form is not None
                    else (v.edit if v and v.edit else MemoryEdit.of(e)),
                    "errors": errors if failed == e.id and errors else {},
                    "available": available_actions(e),
                }
                for e, v in items
            ],
            approved=sum(v.verdict == "approve" for v in decided),
            rejected=sum(v.verdict == "reject" for v in decided),
            log=list(reversed(review.log())),
            failed=failed,
            message=message,
            target=review.target,
        )

    def decide(self, request: Request, form: Mapping[str, str]) -> Response:
        review = self.state.review
        if review is None:
            return self.review(request)
        exp_id = request.path_params["id"]
        verdict = form.get("verdict", "")
        edit = MemoryEdit(form.get("reasoning", ""), form.get("action", ""), form.get("lesson", ""))
        try:
            if verdict == "undo":
                review.undo(exp_id)
            elif verdict in ("approve", "reject"):
                review.decide(
                    exp_id,
                    "approve" if verdict == "approve" else "reject",
                    seen=form.get("etag", ""),
                    reviewer=self.state.reviewer,
                    edit=edit if "reasoning" in form else None,
                )
            else:
                return self.review(request, status=422, message=f"unknown verdict {verdict!r}")
        except EditRejected as exc:
            return self.review(request, status=422, failed=exp_id, errors=exc.errors, form=edit)
        except EditConflict as exc:
            return self.review(request, status=409, failed=exp_id, message=str(exc), form=edit)
        return RedirectResponse(f"/review#m-{quote(exp_id)}", status_code=303)

    def commit(self, request: Request, form: Mapping[str, str]) -> Response:
        review = self.state.review
        if review is None:
            return self.review(request)
        try:
            result = review.commit()
        except EditConflict as exc:
            return self.review(request, status=409, message=str(exc))
        except MemoryStoreError as exc:
            return self.review(
                request, status=500, message=f"the commit failed and changed nothing: {exc}"
            )
        notice = (
            f"Committed: {result.approved} approved into {review.target.ref.path}, "
            f"{result.rejected} rejected."
        )
        return RedirectResponse(f"/review{_qs(notice=notice)}", status_code=303)

    # ---------------------------------------------------------- learning

    def learning(self, request: Request) -> Response:
        folder = self.state.folder
        if folder.kind != "learn":
            return self.pages.problem(
                request,
                404,
                "Not a learning run",
                "Serve a 'dilu learn' output folder to see its learning curve.",
            )
        log = folder.learning_log()
        points = [
            CurvePoint(f"seed {e.seed}", e.success_steps, e.outcome.value, e.memory_size)
            for e in log
        ]
        reviewed = self.state.review.log() if self.state.review is not None else []
        # An approved staged memory moves to the agent's store: link to where it is now.
        holder: dict[str, str] = {}
        for entry in log:
            for added in entry.added:
                for name, handle in self.state.handles.items():
                    if handle.get(added.id) is not None:
                        holder[added.id] = name
                        break
        return self.pages.render(
            request,
            "learning.html",
            log=log,
            curve=learning_curve_svg(points),
            reviewed=reviewed,
            holder=holder,
            refs={e.ref for e in folder.episodes()},
        )

    # ------------------------------------------------------------- files

    def file(self, request: Request) -> Response:
        relative = request.path_params["path"]
        try:
            path = self.state.folder.resolve_file(relative)
        except OutsideFolderError as exc:
            return self.pages.problem(request, 403, "Outside the served folder", str(exc))
        except FileNotFoundError:
            return self.pages.problem(
                request, 404, "No such file", f"The served folder has no file {relative!r}."
            )
        return FileResponse(path)


def _with_form(
    handler: Callable[[Request, Mapping[str, str]], Response],
) -> Callable[[Request], Awaitable[Response]]:
    async def endpoint(request: Request) -> Response:
        data = await request.form()
        form = {k: v for k, v in data.items() if isinstance(v, str)}
        return await run_in_threadpool(handler, request, form)

    return endpoint


class _LocalOnly:
    """Refuses requests for other host names (DNS rebinding) and cross-site form posts."""

    def __init__(self, app: ASGIApp, hosts: set[str]) -> None:
        self.app = app
        self.hosts = hosts

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "http":
            headers = {k.decode("latin-1"): v.decode("latin-1") for k, v in scope["headers"]}
            host = headers.get("host", "")
            name = urlsplit(f"//{host}").hostname or ""
            refusal = ""
            if self.hosts and name not in self.hosts:
                refusal = f"this view answers only to {', '.join(sorted(self.hosts))}, not {name!r}"
            origin = headers.get("origin")
            if (
                not refusal
                and scope["method"] == "POST"
                and origin
                and urlsplit(origin).netloc != host
            ):
                refusal = f"a form from {origin} may not change anything here"
            if refusal:
                response = HTMLResponse(
                    "<!doctype html><title>Refused</title><h1>Refused</h1>"
                    f"<p>{html.escape(refusal)}</p>",
                    status_code=403,
                )
                await response(scope, receive, send)
                return
        await self.app(scope, receive, send)


def create_app(
    folder: ServedFolder, *, reviewer: str | None = None, hosts: set[str] | None = None
) -> Starlette:
    """The web app serving ``folder``.

    Args:
        folder: what to show.
        reviewer: the name recorded in the provenance of edited and reviewed memories
            (default: the user's login name).
        hosts: the host names requests may use (default: ``127.0.0.1``, ``localhost`` and
            ``::1``); an empty set allows any.

    Returns:
        A Starlette application (an ASGI app; serve it with `dilu.view.serve` or uvicorn).
    """
    state = ViewState.of(folder, reviewer)
    h = _Handlers(state)
    routes = [
        Route("/", h.home),
        Route("/runs", h.runs),
        Route("/runs/{ref}", h.episode),
        Route("/runs/{ref}/frames/{step:int}.png", h.frame),
        Route("/runs/{ref}/{step}", h.decision),
        Route("/compare", h.compare),
        Route("/memory", h.memories),
        Route("/memory/{store}/{id}", h.memory),
        Route("/memory/{store}/{id}", _with_form(h.edit_memory), methods=["POST"]),
        Route("/memory/{store}/{id}/delete", _with_form(h.delete_memory), methods=["POST"]),
        Route("/review", h.review),
        Route("/review/commit", _with_form(h.commit), methods=["POST"]),
        Route("/review/{id}", _with_form(h.decide), methods=["POST"]),
        Route("/learning", h.learning),
        Route("/files/{path:path}", h.file),
    ]
    app = Starlette(routes=routes)
    app.state.view = state
    allowed = {"127.0.0.1", "localhost", "::1"} if hosts is None else hosts
    app.add_middleware(_LocalOnly, hosts=allowed)
    return app
