# SPDX-License-Identifier: Apache-2.0
"""Checks fsd_corner_decode's CUDA kernel index arithmetic on a machine without a GPU.

A numpy transcription of cuda/fsd_corner_decode_kernel.cu's fragment bookkeeping (float64): the
A fragments' direct loads from the channels-last hidden maps, the ldmatrix addresses into the padded
weight rows, mma.m16n8k16's A/B/C layouts (csrc/common/cuda_mma.cuh), the epilogue's phase-to-pixel
mapping and the quad reduction. It runs every lane of every warp of every block of a small problem
and compares with fsd_corner_decode_reference in float64. It checks the indexing, not the GPU: edit
it with the kernel, run it before spending device time.

    python tools/fsd_corner_decode_emulate.py [tiles per warp: 1 or 2]
"""
import numpy as np, torch, sys
sys.path.insert(0, str(__import__('pathlib').Path(__file__).resolve().parents[1]))
from priormotion_rt.ops import fsd_corner_decode_reference, fsd_corner_weight
B,T,Cin,C,h,w,K,s = 2,3,64,32,5,7,2,4
MT=int(sys.argv[1]) if len(sys.argv)>1 else 2
g=torch.Generator().manual_seed(0)
hid=torch.randn(B,T,Cin,h,w,generator=g,dtype=torch.float64)
w3=torch.randn(C,Cin,3,3,generator=g,dtype=torch.float64)/24
cw=fsd_corner_weight(w3,s)
base=torch.randn(B,C,h*s,w*s,generator=g,dtype=torch.float64)
w2=torch.randn(K,C,generator=g,dtype=torch.float64); b2=torch.randn(K,generator=g,dtype=torch.float64)
ref=fsd_corner_decode_reference(hid,cw,base,w2,b2,s,torch.float64).numpy()
# memory images
hidm=hid.permute(0,1,3,4,2).contiguous().numpy().reshape(-1)   # (B,T,h,w,Cin): stride_t = h*w*Cin
stride_b, stride_t = T*h*w*Cin, h*w*Cin
wc=cw.permute(0,2,3,1).contiguous().numpy().reshape(512,256)   # channels-last corner weight
basem=base.permute(0,2,3,1).contiguous().numpy().reshape(-1)
H,W=h*s,w*s
aw=w+1; anchors=(h+1)*aw; rows=B*T*anchors
out=np.full(B*T*K*H*W, np.nan)
kWarps=8; kRowPad=264
def pair(mem,off): return mem[off:off+2].copy()
nblocks=(rows+kWarps*16*MT-1)//(kWarps*16*MT)
for blk in range(nblocks):
  # smem image per phase: rows of 264
  for warp in range(kWarps):
    row0=(blk*kWarps+warp)*16*MT
    # per lane state
    a=np.zeros((32,MT,16,4,2)); ay=np.zeros((32,MT,2),int); ax=np.zeros((32,MT,2),int); mp=np.zeros((32,MT,2),int)
    for lane in range(32):
      gr,q=lane>>2,lane&3
      for mt in range(MT):
        for half in range(2):
          r=row0+mt*16+half*8+gr; ok=r<rows
          m=r//anchors if ok else 0; an=r-m*anchors if ok else 0
          mp[lane,mt,half]=m; ay[lane,mt,half]=an//aw if ok else -(1<<20); ax[lane,mt,half]=an-(an//aw)*aw
          b,t=m//T,m%T; hm=b*stride_b+t*stride_t
          for tap in range(4):
            y=ay[lane,mt,half]-1+(tap>>1); x=ax[lane,mt,half]-1+(tap&1)
            inn= ok and 0<=y<h and 0<=x<w
            p=hm+((y if inn else 0)*w+(x if inn else 0))*Cin+2*q
            for j in range(4):
              a[lane,mt,tap*4+j,half]=pair(hidm,p+j*16) if inn else 0
              a[lane,mt,tap*4+j,half+2]=pair(hidm,p+j*16+8) if inn else 0
    for p in range(16):
      ws=np.zeros(32*kRowPad); 
      for r in range(32): ws[r*kRowPad:r*kRowPad+256]=wc[p*32+r]
      acc=np.zeros((32,MT,4,4))
      for kk in range(16):
        bf=np.zeros((32,2,4,2))
        for pr in range(2):
          # ldmatrix: lane l gives address of row l%8 of matrix l//8
          addr=[((l>>4)*8+(l&7))*kRowPad+((l>>3)&1)*8 + pr*16*kRowPad+kk*16 for l in range(32)]
          for l in range(32):
            gg,qq=l>>2,l&3
            for j in range(4):
              rowaddr=addr[j*8+gg]
              bf[l,pr,j]=ws[rowaddr+2*qq:rowaddr+2*qq+2]
        for mt in range(MT):
          for nt in range(4):
            A=np.zeros((16,16)); Bm=np.zeros((16,8))
            for l in range(32):
              gg,qq=l>>2,l&3
              A[gg,2*qq:2*qq+2]=a[l,mt,kk,0]; A[gg+8,2*qq:2*qq+2]=a[l,mt,kk,1]
              A[gg,8+2*qq:10+2*qq]=a[l,mt,kk,2]; A[gg+8,8+2*qq:10+2*qq]=a[l,mt,kk,3]
              b0=bf[l,nt>>1,(nt&1)*2]; b1=bf[l,nt>>1,(nt&1)*2+1]
              Bm[2*qq:2*qq+2,gg]=b0; Bm[8+2*qq:10+2*qq,gg]=b1
            Cm=A@Bm
            for l in range(32):
              gg,qq=l>>2,l&3
              acc[l,mt,nt,0:2]+=Cm[gg,2*qq:2*qq+2]; acc[l,mt,nt,2:4]+=Cm[gg+8,2*qq:2*qq+2]
      qy,qx=p//4,p%4
      for mt in range(MT):
        for half in range(2):
          S=np.zeros((32,K)); val=np.zeros(32,bool); YX=[None]*32
          for l in range(32):
            gg,qq=l>>2,l&3
            Y=4*ay[l,mt,half]+qy-1; X=4*ax[l,mt,half]+qx-1
            v= 0<=Y<H and 0<=X<W; val[l]=v; YX[l]=(Y,X)
            b=mp[l,mt,half]//T
            bp=((b*H+(Y if v else 0))*W+(X if v else 0))*C+2*qq
            for nt in range(4):
              bv=pair(basem,bp+nt*8) if v else np.zeros(2)
              v0=max(acc[l,mt,nt,half*2]+bv[0],0); v1=max(acc[l,mt,nt,half*2+1]+bv[1],0)
              for k in range(K):
                wl0=w2[k,nt*8+2*qq].item(); wl1=w2[k,nt*8+2*qq+1].item()
                S[l,k]+=wl0*v0+wl1*v1
          for x in (1,2):
            S=S+S[[l^x for l in range(32)]]
          for l in range(32):
            qq=l&3
            if val[l] and qq<K:
              Y,X=YX[l]
              out[(mp[l,mt,half]*K+qq)*H*W+Y*W+X]=S[l,qq]+b2[qq].item()
out=out.reshape(B,T,K,H,W)
err = np.nanmax(np.abs(out - ref))
print(f"tiles per warp {MT}: {int(np.isnan(out).sum())} output values never written, "
      f"max |emulated - float64 reference| {err:.3g}")
sys.exit(0 if not np.isnan(out).any() and err < 1e-9 else 1)
