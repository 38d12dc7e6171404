; A core given up by a waiting worker of a team (tdem.solver.step). Taichi links this bitcode into
; the kernel that calls it and the symbol is resolved in each process: a function's address baked
; into a kernel, Taichi's other kind of external call, goes stale in Taichi's offline cache.
; The data layout is x86-64 Linux's (Taichi's kernels'), where a team runs. yield.bc is made from
; this file by an LLVM assembler no newer than Taichi's LLVM:
;     llvm-as yield.ll -o yield.bc
target datalayout = "e-m:e-p270:32:32-p271:32:32-p272:64:64-i64:64-f80:128-n8:16:32:64-S128"
target triple = "x86_64-pc-linux-gnu"

declare i32 @sched_yield()

define void @tdem_yield() {
  %1 = call i32 @sched_yield()
  ret void
}
