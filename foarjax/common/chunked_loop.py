"""A jitted time loop ``init -> lax.scan(body) -> finish`` that can run as one call or in chunks.

    loop = ChunkedLoop(init, body, finish, num_steps=300, steps_per_call=None)
    out = loop(*args)                 # one jitted call: init, scan over all steps, finish
    loop = ChunkedLoop(init, body, finish, num_steps=300, steps_per_call=25)
    out = loop(*args)                 # jitted init, 12 jitted calls of a 25-step scan, jitted finish

The two modes compute the same thing (same ops per step; the outputs agree to float rounding, and are
bit-identical on the CPU in our tests). Chunks keep every array on the device: only the step offset goes
in and the chunk's outputs stay device arrays until ``finish`` concatenates them. One call is the fastest
on the GPUs measured (docs/performance.md: chunks cost 7-18 % at 1 env); chunks are there for a backend
where a long scan around MJX physics is slow, and to report progress between them (``on_chunk``).

Contract. ``init(*args) -> (carry, extras)``; ``body(carry, t, extras) -> (carry, outputs)`` with ``t`` a
scalar int32 step index; ``finish(carry, outputs, extras, *args) -> result`` where every leaf of
``outputs`` is stacked over steps on axis 0 (``num_steps`` long). ``extras`` holds loop-invariant arrays
(network weights, keys): they are passed to every chunk as arguments, never baked in as constants.
"""

from __future__ import annotations

from typing import Callable, Optional

import jax
import jax.numpy as jnp


def _concat_steps(pieces):
    return jax.tree.map(lambda *xs: jnp.concatenate(xs, axis=0), *pieces)


class ChunkedLoop:
    """See the module docstring. ``steps_per_call``: None (or >= num_steps) = one call."""

    def __init__(self, init: Callable, body: Callable, finish: Callable, *, num_steps: int,
                 steps_per_call: Optional[int] = None):
        if num_steps < 1:
            raise ValueError(f"num_steps must be >= 1, got {num_steps}")
        if steps_per_call is not None and steps_per_call < 1:
            raise ValueError(f"steps_per_call must be >= 1 or None, got {steps_per_call}")
        self.num_steps = int(num_steps)
        self.steps_per_call = None if steps_per_call is None or steps_per_call >= num_steps else int(steps_per_call)
        self._init, self._body, self._finish = init, body, finish

        def scan(carry, extras, first, length):
            return jax.lax.scan(lambda c, t: body(c, t, extras), carry, first + jnp.arange(length, dtype=jnp.int32))

        def whole(*args):
            carry, extras = init(*args)
            carry, outputs = scan(carry, extras, jnp.int32(0), self.num_steps)
            return finish(carry, outputs, extras, *args)

        self._whole = jax.jit(whole)
        self._init_jit = jax.jit(init)
        self._chunk_jit = jax.jit(scan, static_argnums=3)
        self._finish_jit = jax.jit(lambda carry, pieces, extras, *args: finish(carry, _concat_steps(pieces), extras, *args))

    @property
    def chunk_lengths(self) -> list[int]:
        """Steps per call, in order (one entry when the loop runs as one call)."""
        if self.steps_per_call is None:
            return [self.num_steps]
        full, rest = divmod(self.num_steps, self.steps_per_call)
        return [self.steps_per_call] * full + ([rest] if rest else [])

    def __call__(self, *args, on_chunk: Optional[Callable[[int, int], None]] = None):
        """Run the loop; ``on_chunk(steps_done, num_steps)`` is called after each chunk (chunked mode)."""
        if self.steps_per_call is None:
            return self._whole(*args)
        chunk = lambda length, carry, extras, first: self._chunk_jit(carry, extras, first, length)
        return self._run_chunks(self._init_jit, chunk, self._finish_jit, args, on_chunk)

    def _run_chunks(self, init, chunk, finish, args, on_chunk):
        carry, extras = init(*args)
        pieces, first = [], 0
        for length in self.chunk_lengths:
            carry, outputs = chunk(length, carry, extras, jnp.int32(first))
            pieces.append(outputs)
            first += length
            if on_chunk is not None:
                on_chunk(first, self.num_steps)
        return finish(carry, pieces, extras, *args)

    def compile(self, *args) -> Callable:
        """Compile every piece for these argument shapes now; returns a callable with ``__call__``'s
        signature that runs the compiled pieces (so compile time can be measured apart from run time)."""
        if self.steps_per_call is None:
            compiled = self._whole.lower(*args).compile()
            return lambda *a, on_chunk=None: compiled(*a)
        carry, extras = jax.eval_shape(self._init, *args)
        init_c = self._init_jit.lower(*args).compile()
        chunk_c, outputs = {}, {}
        for length in set(self.chunk_lengths):
            lowered = self._chunk_jit.lower(carry, extras, jnp.int32(0), length)
            chunk_c[length], outputs[length] = lowered.compile(), lowered.out_info[1]
        pieces = [outputs[length] for length in self.chunk_lengths]
        finish_c = self._finish_jit.lower(carry, pieces, extras, *args).compile()
        chunk = lambda length, c, e, first: chunk_c[length](c, e, first)
        return lambda *a, on_chunk=None: self._run_chunks(init_c, chunk, finish_c, a, on_chunk)
