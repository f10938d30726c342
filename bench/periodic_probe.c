#define _GNU_SOURCE
// The platform's floor for bench/bus.py: a periodic loop in C, clock_nanosleep(TIMER_ABSTIME) to
// a 2 ms grid at SCHED_FIFO, mlockall, no Python. Same missed-cycle rule as drivers.cia402.realtime.CycleTimer
// (a due time passed by a whole period or more before the wake-up). Usage: periodic_probe SECONDS PRIORITY SPIN_NS PERIOD_NS
// Prints one JSON line (stalls: [due time CLOCK_MONOTONIC s, lateness s] of wake-ups a period or more late).
#include <stdio.h>
#include <stdlib.h>
#include <time.h>
#include <sched.h>
#include <sys/mman.h>
static int cmp(const void*a,const void*b){double x=*(double*)a,y=*(double*)b;return x<y?-1:x>y;}
int main(int argc,char**argv){
  double secs=argc>1?atof(argv[1]):60; int prio=argc>2?atoi(argv[2]):50; long spin_ns=argc>3?atol(argv[3]):0;
  long period=argc>4?atol(argv[4]):2000000; long n=(long)(secs*1e9/period);
  struct sched_param p={.sched_priority=prio}; if(prio&&sched_setscheduler(0,SCHED_FIFO,&p))perror("fifo");
  mlockall(MCL_CURRENT|MCL_FUTURE);
  double*late=malloc(n*sizeof(double)); long missed=0;
  double stall_t[256], stall_l[256]; int nstall=0;
  struct timespec dl,now; clock_gettime(CLOCK_MONOTONIC,&dl);
  for(long i=0;i<n;i++){
    dl.tv_nsec+=period; while(dl.tv_nsec>=1000000000){dl.tv_nsec-=1000000000;dl.tv_sec++;}
    struct timespec w=dl; w.tv_nsec-=spin_ns; if(w.tv_nsec<0){w.tv_nsec+=1000000000;w.tv_sec--;}
    clock_nanosleep(CLOCK_MONOTONIC,TIMER_ABSTIME,&w,NULL);
    do clock_gettime(CLOCK_MONOTONIC,&now); while(spin_ns && (now.tv_sec<dl.tv_sec||(now.tv_sec==dl.tv_sec&&now.tv_nsec<dl.tv_nsec)));
    double l=(now.tv_sec-dl.tv_sec)+(now.tv_nsec-dl.tv_nsec)*1e-9; late[i]=l;
    if(l>=period*1e-9&&nstall<256){stall_t[nstall]=dl.tv_sec+dl.tv_nsec*1e-9;stall_l[nstall++]=l;}
    if(l>=period*1e-9){long k=(long)(l/(period*1e-9)); missed+=k; long add=k*period; dl.tv_nsec+=add; while(dl.tv_nsec>=1000000000){dl.tv_nsec-=1000000000;dl.tv_sec++;}}
  }
  qsort(late,n,sizeof(double),cmp);
  printf("{\"cycles\": %ld, \"missed\": %ld, \"median_ms\": %.4f, \"p99_ms\": %.4f, \"max_ms\": %.4f, \"stalls\": [",
         n, missed, late[n/2]*1e3, late[(long)(n*0.99)]*1e3, late[n-1]*1e3);
  for(int i=0;i<nstall;i++)printf("%s[%.6f, %.6f]",i?", ":"",stall_t[i],stall_l[i]);
  printf("]}\n");
}
